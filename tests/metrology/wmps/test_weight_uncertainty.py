"""Weights are estimates (issue 10): the w-test and the point regions allow for the
uncertainty of per-plane sigmas taken from S scans of reference receivers.

The sessions are simulated with the independent forward model of
``tests.support.wmps_sessions`` (no metrology.wmps code): 4 transmitters, 6 reference
receivers with S = 20 scans each (the issue's case: sigma ratios of ~1.3 at the 90th
percentile), 200 points per session with Gaussian angle noise only, each point with the
sigma of its region (nearest reference) -- so every plane rejection is a false one.
"""

from __future__ import annotations

import numpy as np
import pytest

from metrology.wmps import ReferenceField, Transmitter, position
from tests.support.wmps_sessions import independent_angles, independent_network

ALPHA = 0.001
S_SCANS = 20
N_SESSIONS = 30
N_POINTS = 200


def _sessions(seed: int = 2026):
    rng = np.random.default_rng(seed)
    for _ in range(N_SESSIONS):
        P, R, T = independent_network(rng, 4)
        trs = [Transmitter(P[i], R[i], T[i]) for i in range(4)]
        centres = rng.uniform([1500, 1500, 600], [4500, 4500, 2200], (6, 3))
        sig = rng.uniform(5e-6, 4e-5, (6, 4, 2))  # rad, per region and plane
        th_ref = independent_angles(P, R, T, centres)
        scans = th_ref[:, None] + rng.normal(size=(6, S_SCANS, 4, 2)) * sig[:, None]
        X = rng.uniform([1000, 1000, 300], [5000, 5000, 2500], (N_POINTS, 3))
        region = np.argmin(((X[:, None] - centres[None]) ** 2).sum(-1), axis=1)
        th = independent_angles(P, R, T, X) + rng.normal(size=(N_POINTS, 4, 2)) * sig[region]
        yield trs, ReferenceField.from_scans(scans, centres), X, th


@pytest.fixture(scope="module")
def tallies() -> dict[bool, dict[str, float]]:
    out = {}
    data = list(_sessions())
    for wu in (True, False):
        rej = planes = inside = points = 0
        for trs, refs, X, th in data:
            res = position(trs, th, method="angle-dynamic", references=refs, alpha=ALPHA,
                           remove_outliers=True, weight_uncertainty=wu)
            ok = res.ok
            rej += int(res.rejected[ok].sum())
            planes += int(res.used[ok].sum() + res.rejected[ok].sum())
            e = res.positions[ok] - X[ok]
            m2 = np.einsum("ki,kij,kj->k", e, np.linalg.inv(res.covariance[ok]), e)
            inside += int(np.sum(m2 <= res.coverage_factor[ok] ** 2))
            points += int(ok.sum())
        out[wu] = {"rejections": rej, "planes": planes, "coverage": inside / points,
                   "points": points}
    print(f"\nS = {S_SCANS}, {N_SESSIONS} sessions x {N_POINTS} points: "
          f"carried: {out[True]}; exact-sigma: {out[False]}; alpha x planes = "
          f"{ALPHA * out[True]['planes']:.1f}")
    return out


def test_false_plane_rejections_within_2x_of_alpha(tallies) -> None:
    t = tallies[True]
    expected = ALPHA * t["planes"]  # 48 for 48000 planes
    # within 2x of alpha, and the band is far wider than the binomial scatter (sd ~ 7)
    assert t["points"] == N_SESSIONS * N_POINTS
    assert expected / 2 <= t["rejections"] <= 2 * expected


def test_95_percent_regions_cover_94_to_96_percent(tallies) -> None:
    # 6000 points: binomial sd 0.28 %
    assert 0.94 <= tallies[True]["coverage"] <= 0.96


def test_exact_sigma_treatment_fails_both_bands(tallies) -> None:
    """The old treatment (sigmas taken as exact) on the same data: the assertions above
    can fail."""
    t = tallies[False]
    assert t["rejections"] > 2 * ALPHA * t["planes"]
    assert t["coverage"] < 0.94


def test_dof_of_the_weights_scans_distance_and_idw() -> None:
    pos = np.array([[0.0, 0, 0], [2000.0, 0, 0]])
    sig = np.array([[[1e-5, 2e-5]], [[3e-5, 1e-5]]])
    n = np.array([[[21, 11]], [[41, 41]]])
    refs = ReferenceField(pos, sig, n)
    X = np.array([[0.0, 0, 0], [500.0, 0, 0], [1900.0, 0, 0]])
    nu = refs.dof_at(X, "nearest")
    np.testing.assert_allclose(nu[:, 0, 0], [20, 20, 40])
    np.testing.assert_allclose(nu[:, 0, 1], [10, 10, 40])
    # distance term: u_rel^2 = 1 / (2 nu) + (g d)^2, nu = 1 / (2 u_rel^2)
    g = 0.1  # 10 % per metre
    nug = refs.dof_at(X, "nearest", growth_per_m=g)
    assert nug[0, 0, 0] == pytest.approx(20)
    assert nug[1, 0, 0] == pytest.approx(1 / (2 * (1 / 40 + (g * 0.5) ** 2)))
    assert nug[2, 0, 0] == pytest.approx(1 / (2 * (1 / 80 + (g * 0.1) ** 2)))
    # idw midway: Welch-Satterthwaite of the blended variances
    nui = refs.dof_at(np.array([[1000.0, 0, 0]]), "idw")
    a = np.array([1e-5, 3e-5]) ** 2  # equal distance weights
    assert nui[0, 0, 0] == pytest.approx(a.sum() ** 2 / (a[0] ** 2 / 20 + a[1] ** 2 / 40))
    with pytest.raises(Exception, match="growth"):
        refs.dof_at(X, growth_per_m=-1.0)


def test_exact_sigmas_leave_the_result_unchanged() -> None:
    rng = np.random.default_rng(4)
    P, R, T = independent_network(rng, 4)
    trs = [Transmitter(P[i], R[i], T[i]) for i in range(4)]
    X = rng.uniform([1000, 1000, 300], [5000, 5000, 2500], (50, 3))
    th = independent_angles(P, R, T, X) + rng.normal(0, 2e-5, (50, 4, 2))
    a = position(trs, th, method="angle-fixed", sigma=2e-5)
    b = position(trs, th, method="angle-fixed", sigma=2e-5, sigma_dof=19)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert np.all(np.isinf(a.coverage_dof)) and a.coverage_factor[0] == pytest.approx(2.7955,
                                                                                        abs=1e-4)
    assert np.all(b.coverage_factor > a.coverage_factor)
    # Kenward-Roger: estimated weights make the covariance larger than N^-1
    assert np.all(np.linalg.eigvalsh(b.covariance - a.covariance) > -1e-18)
    d = b.to_dict()
    assert d["coverage"]["probability"] == 0.95 and len(d["coverage"]["k"]) == 50
