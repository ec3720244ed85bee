"""Honest uncertainties: linearised covariance vs 2000 simulated repeats (batched)."""

from __future__ import annotations

import numpy as np
import pytest

from metrology.adjustment.schur import schur_lm
from metrology.multilateration import SelfCalOptions, self_calibrate
from metrology.multilateration._fast import (
    FastProblem,
    fast_lm,
    fast_statistics,
    frozen_newton,
)
from metrology.multilateration.model import Model, frame_321, free_columns, pack
from metrology.multilateration.simulate import (
    exact_lengths,
    paper_layout,
    perturb,
    random_targets,
    ring_layout,
    simulate_lengths,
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


@pytest.mark.parametrize("absolute", [False, True])
def test_batched_monte_carlo_trials_equal_full_per_trial_solves(absolute):
    """The Monte Carlo's frozen-normal-matrix iteration (all trials in one batch) ends at
    each trial's own least-squares solution: the same as a full Levenberg-Marquardt solve of
    that trial, with absolute distances and with missing readings too."""
    rng = np.random.default_rng(77)
    S, H = ring_layout(6), np.array([1500.0, 1500.0, 2000.0])
    T = random_targets(25, rng)
    L, A = simulate_lengths(S, H, T, SIGMA, rng, SIGMA if absolute else None)
    y = np.concatenate([L, A], axis=1) if absolute else L
    y[3, 1] = np.nan  # missing readings
    y[10, 4] = np.nan
    w = np.where(np.isfinite(y), 1.0 / SIGMA ** 2, 0.0)
    n = 6
    cols = free_columns(n, "321")
    R, t = frame_321(S)
    q0 = pack((S - t) @ R.T, (H - t) @ R.T)
    T0 = (T - t) @ R.T
    ref = fast_lm(FastProblem(y, w, n, absolute, cols), q0, T0)
    assert ref.converged
    st = fast_statistics(FastProblem(y, w, n, absolute, cols), ref)
    trials = y[None] + SIGMA * rng.standard_normal((30, *y.shape))
    theta, P, status, iters = frozen_newton(trials, w, n, absolute, cols, ref.q, ref.T,
                                            st.Qss, ref.E, ref.Cinv)
    assert status.all() and iters.max() <= 5
    for k in range(trials.shape[0]):
        full = fast_lm(FastProblem(trials[k], w, n, absolute, cols), ref.q, ref.T)
        assert full.converged
        assert np.abs(theta[k] - full.q[cols]).max() < 1e-6
        assert np.abs(P[k] - full.T).max() < 1e-6
    # the trials really moved: their scatter is of the size of the linearised sigmas
    spread = theta.std(axis=0, ddof=1) / np.sqrt(np.diag(st.Qss))
    assert 0.5 < np.median(spread) < 1.5
