"""Honest uncertainties: linearised covariance vs 2000 simulated repeats (batched)."""

from __future__ import annotations

import numpy as np

from metrology.adjustment.schur import schur_lm
from metrology.multilateration import SelfCalOptions, self_calibrate
from metrology.multilateration.model import Model, free_columns, pack
from metrology.multilateration.simulate import (
    exact_lengths,
    paper_layout,
    perturb,
    random_targets,
)

SIGMA = 0.001
REPEATS = 2000


def test_linearised_sigma_matches_repeats_and_covers_truth():
    rng = np.random.default_rng(20240601)
    S, H = paper_layout()
    T = random_targets(20, rng)
    exact, _ = exact_lengths(S, H, T)
    # reference solution (covariance) from one noisy session via the public API
    L0 = exact + SIGMA * rng.standard_normal(exact.shape)
    res = self_calibrate(L0, SIGMA, nominal=perturb(S, 200, rng), home=perturb(H, 200, rng))
    lin = np.sqrt(np.diag(res.covariance_apriori))
    # REPEATS independent sessions from the truth, solved in one batch
    cols = free_columns(4, "321")
    Ls = exact + SIGMA * rng.standard_normal((REPEATS, *exact.shape))
    model = Model(Ls, 4, False, np.zeros(15), cols)
    truth = pack(S, H)[cols]
    th0 = np.broadcast_to(truth, (REPEATS, 9))
    fit = schur_lm(model, th0, np.broadcast_to(T, (REPEATS, 20, 3)), np.full((20, 4), 1e6))
    assert np.all(fit.status > 0)
    err = fit.theta - truth
    scatter = err.std(axis=0, ddof=1)
    ratio = scatter / lin
    # sampling error of a std from 2000 repeats: ~1.6 %; 10 % is a failing band
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
    z = err / lin
    coverage = np.mean(np.abs(z) <= 1.959964)
    assert 0.94 <= coverage <= 0.96, coverage
    # per-parameter coverage is also sane
    assert np.all(np.mean(np.abs(z) <= 1.959964, axis=0) > 0.92)
    # biases are negligible against the sigma
    assert np.all(np.abs(err.mean(axis=0)) < 4 * lin / np.sqrt(REPEATS))


def test_monte_carlo_option_agrees_with_linearisation():
    rng = np.random.default_rng(11)
    S, H = paper_layout()
    T = random_targets(20, rng)
    exact, _ = exact_lengths(S, H, T)
    L = exact + SIGMA * rng.standard_normal(exact.shape)
    res = self_calibrate(L, SIGMA, nominal=perturb(S, 200, rng), home=perturb(H, 200, rng),
                         options=SelfCalOptions(monte_carlo_trials=1000, seed=5))
    mc = res.monte_carlo
    assert mc["trials"] == 1000 and mc["converged"] == 1000
    ratio = np.array(mc["ratio"])
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
    assert np.allclose(mc["linear_sigmas"], np.sqrt(np.diag(res.covariance_apriori)))
    assert res.to_dict()["monte_carlo"]["sigmas"] == mc["sigmas"]


def test_monte_carlo_free_datum():
    rng = np.random.default_rng(12)
    S, H = paper_layout()
    T = random_targets(20, rng)
    exact, _ = exact_lengths(S, H, T)
    L = exact + SIGMA * rng.standard_normal(exact.shape)
    res = self_calibrate(L, SIGMA, nominal=S, home=H,
                         options=SelfCalOptions(datum="free", monte_carlo_trials=600, seed=1))
    ratio = np.array(res.monte_carlo["ratio"])
    assert np.all(np.abs(ratio - 1) < 0.15), ratio
