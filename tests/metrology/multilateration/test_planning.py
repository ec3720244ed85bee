"""Layout planning: Table 2 (sum of variances vs z4) from the linearised covariance."""

from __future__ import annotations

import numpy as np
import pytest

from metrology.errors import DataError, GeometryError
from metrology.multilateration import compare_layouts, plan_layout
from metrology.multilateration.simulate import (
    PAPER_Z4,
    exact_lengths,
    paper_layout,
    random_targets,
    ring_layout,
)

SIGMA = 0.001
Z4 = [-4000, -3000, -2000, PAPER_Z4, -500, -200, -100, -50, 50, 100, 200, 500]
PAPER_TABLE2 = [0.0083, 0.0044, 0.0025, 0.0020, 0.0022, 0.0038, 0.0099, 0.0354, 0.0391,
                0.0116, 0.0044, 0.0023]


@pytest.fixture(scope="module")
def sweep():
    rng = np.random.default_rng(2002)
    sets = random_targets(20, rng, batch=(100,))
    out = {}
    for z4 in Z4:
        S, H = paper_layout(z4)
        out[z4] = np.median([plan_layout(S, T, SIGMA, home=H, grid_shape=None)
                             .sum_of_variances for T in sets])
    return out


def test_table2_minimum_near_nominal(sweep):
    neg = [z for z in Z4 if z < 0]
    best = min(neg, key=lambda z: sweep[z])
    assert best == PAPER_Z4
    assert 0.0012 < sweep[PAPER_Z4] < 0.003  # paper: 0.0020 mm^2
    # flat near the nominal, sharp rise towards the coplanar layout
    assert sweep[-2000] < 1.3 * sweep[PAPER_Z4]
    assert sweep[-50] > 8 * sweep[PAPER_Z4]
    assert sweep[50] > 8 * sweep[PAPER_Z4]
    assert sweep[-100] > 3 * sweep[PAPER_Z4]
    # same shape as the paper's Monte Carlo: every value within a factor 2
    ratio = np.array([sweep[z] for z in Z4]) / np.array(PAPER_TABLE2)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_plan_fields_and_pdop_map():
    rng = np.random.default_rng(1)
    S, H = paper_layout()
    T = random_targets(20, rng)
    pl = plan_layout(S, T, SIGMA, home=H, grid_shape=(5, 5, 5))
    assert pl.parameter_names[0] == "x2" and len(pl.parameter_sigmas) == 9
    assert pl.pdop_map.values.shape == (5, 5, 5)
    assert pl.sum_of_variances == pytest.approx(np.sum(pl.parameter_sigmas ** 2))
    assert pl.dof == 11
    d = pl.to_dict()
    assert len(d["pdop_map"]["values"]) == 5
    free = plan_layout(S, T, SIGMA, home=H, datum="free", grid_shape=None)
    assert len(free.parameter_names) == 15


def test_coplanar_plan_raises():
    rng = np.random.default_rng(1)
    S, H = paper_layout(0.0)
    with pytest.raises(GeometryError, match="singular"):
        plan_layout(S, random_targets(20, rng), SIGMA, home=H, grid_shape=None)


def test_compare_layouts_side_by_side():
    """Three layouts of Table 2 for one target plan: ranked as the paper's sweep says
    (nominal z4 first), each row's variance sum equals the layout's own plan, and every
    comparable figure is the same when the whole set-up is moved rigidly (all layouts are
    judged on the same physical points)."""
    rng = np.random.default_rng(11)
    T = random_targets(20, rng)
    lays = [paper_layout(z)[0] for z in (-200.0, PAPER_Z4, -4000.0)]
    H = paper_layout()[1]
    box = (np.array([0.0, 0.0, 500.0]), np.array([3000.0, 3000.0, 3500.0]))
    cmp = compare_layouts(lays, T, SIGMA, names=["flat", "nominal", "deep"], homes=[H] * 3,
                          volume=box, grid_shape=(7, 7, 7))
    assert cmp.criterion == "sum_of_variances" and cmp.best == "nominal"
    for row, S in zip(cmp.rows, lays, strict=True):
        own = plan_layout(S, T, SIGMA, home=H, grid_shape=None)
        assert row["sum_of_variances"] == pytest.approx(own.sum_of_variances, rel=1e-12)
        assert 0.0 <= row["zone_fraction"] <= 1.0 and row["target_pdop_max"] >= 1.0
    by = {r["name"]: r for r in cmp.rows}
    assert by["flat"]["sum_of_variances"] > 1.5 * by["nominal"]["sum_of_variances"]
    # rigid motion of layouts, home, targets and volume (a quarter turn about z and a
    # shift, so the box stays axis-aligned and its grid maps onto itself): the same figures
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([250.0, -100.0, 30.0])

    def move(X):
        return X @ R.T + t

    c = np.array([move(box[0]), move(box[1])])
    moved = compare_layouts([move(S) for S in lays], move(T), SIGMA,
                            names=["flat", "nominal", "deep"], homes=[move(H)] * 3,
                            volume=(c.min(axis=0), c.max(axis=0)), grid_shape=(7, 7, 7))
    assert moved.ranking == cmp.ranking
    for a, b in zip(cmp.rows, moved.rows, strict=True):
        for key in ("sum_of_variances", "target_sigma_rms", "zone_fraction",
                    "volume_pdop_median", "target_pdop_max"):
            assert a[key] == pytest.approx(b[key], rel=1e-9), key


def test_compare_layouts_with_different_station_counts_ranks_by_target_sigma():
    rng = np.random.default_rng(12)
    T = random_targets(30, rng)
    S4, H = paper_layout()
    S6 = ring_layout(6)
    cmp = compare_layouts([S4, S6], T, SIGMA, names=["four", "six"], homes=[H, H],
                          grid_shape=(5, 5, 5))
    assert cmp.criterion == "target_sigma_rms"
    rms = {r["name"]: r["target_sigma_rms"] for r in cmp.rows}
    assert list(cmp.ranking) == sorted(rms, key=rms.get)
    d = cmp.to_dict()
    assert d["best"] == cmp.ranking[0] and len(d["rows"]) == 2


def test_compare_layouts_reports_a_degenerate_layout_and_ranks_the_others():
    rng = np.random.default_rng(13)
    T = random_targets(20, rng)
    S, H = paper_layout()
    cmp = compare_layouts([S, paper_layout(0.0)[0]], T, SIGMA, names=["ok", "flat"],
                          homes=[H, H], grid_shape=None)
    flat = cmp.rows[1]
    assert flat["status"] == "degenerate" and flat["reason"] == "ill_conditioned"
    assert "singular" in flat["message"] and cmp.plans[1] is None
    assert cmp.ranking == ("ok",)
    with pytest.raises(GeometryError) as err:
        compare_layouts([paper_layout(0.0)[0]], T, SIGMA, homes=[H], grid_shape=None)
    assert err.value.field == "layouts"
    with pytest.raises(DataError) as err:
        compare_layouts([S, S], T[:, :2], SIGMA, grid_shape=None)
    assert err.value.field == "layouts[0].targets"
    with pytest.raises(DataError, match="unique"):
        compare_layouts([S, S], T, SIGMA, names=["a", "a"], grid_shape=None)


def test_planned_sigmas_match_the_scatter_of_simulated_calibrations():
    """A plan is a promise: the predicted sigmas of a 6-station layout with ADM distances
    (no data) equal the scatter of 1000 simulated self-calibrations of that plan, for the
    system parameters and for the targets."""
    from metrology.adjustment.schur import schur_lm
    from metrology.multilateration.model import Model, frame_321, free_columns, pack

    rng = np.random.default_rng(31)
    S0, H0 = ring_layout(6), np.array([1500.0, 1500.0, 2000.0])
    T0 = random_targets(15, rng)
    R, t = frame_321(S0)
    S, H, T = ((X - t) @ R.T for X in (S0, H0, T0))  # the plan's own datum frame
    sig_abs = 0.002
    pl = plan_layout(S0, T0, SIGMA, home=H0, absolute_sigma=sig_abs, grid_shape=None)
    rel, absd = exact_lengths(S, H, T)
    N = 1000
    y = np.concatenate([rel, absd], axis=1)
    noise = np.concatenate([np.full(6, SIGMA), np.full(6, sig_abs)])
    ys = y + noise * rng.standard_normal((N, *y.shape))
    cols = free_columns(6, "321")
    truth = pack(S, H)[cols]
    w = np.broadcast_to(1.0 / noise ** 2, y.shape)
    fit = schur_lm(Model(ys, 6, True, np.zeros(21), cols), np.broadcast_to(truth, (N, 15)),
                   np.broadcast_to(T, (N, 15, 3)), w)
    assert np.all(fit.status > 0)
    ratio = (fit.theta - truth).std(axis=0, ddof=1) / pl.parameter_sigmas
    assert np.all(np.abs(ratio - 1) < 0.12), ratio  # sampling error of a std: ~2.2 %
    tratio = (fit.points - T).std(axis=0, ddof=1) / pl.target_sigmas
    assert np.all(np.abs(tratio - 1) < 0.15), tratio
    assert np.allclose(pl.stations, S) and np.allclose(pl.targets, T)
