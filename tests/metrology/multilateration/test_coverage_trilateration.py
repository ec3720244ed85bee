"""Honest coverage of measurement with a calibrated network (issue 10).

Each repeat simulates a calibration session of the paper's 4 x 20 layout (dof 11),
self-calibrates it, then measures new points with fresh length noise and trilaterates them
with that calibration.  A point's covariance = length noise (a-priori sigma, infinite dof) +
the propagated s0^2-scaled calibration covariance (dof 11); its 95 % ellipsoid uses
k^2 = 3 F(0.95; 3, nu) with the Welch-Satterthwaite dof nu of the combination.  Over the
repeats the ellipsoids (and the per-coordinate t intervals) must cover about 95 %.
The sessions are simulated here, independently of the package's helpers.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from metrology.multilateration import SelfCalOptions, self_calibrate, trilaterate
from tests.metrology.multilateration.test_coverage_selfcal import (
    PAPER_BOX,
    PAPER_HOME,
    PAPER_STATIONS,
    SIGMA,
    frame321,
    simulate,
)

N_REPEATS = 1000
POINTS = 10


@pytest.fixture(scope="module")
def repeats() -> dict:
    rng = np.random.default_rng(7)
    B, P0 = PAPER_STATIONS, PAPER_HOME
    R, o = frame321(B)
    d2, k3, d2_noise, ax_ok, ax_ok_normal, nu, chi = [], [], [], [], [], [], []
    for s in range(N_REPEATS):
        _T, L = simulate(rng, B, P0, 20, PAPER_BOX)
        cal = self_calibrate(L, SIGMA, nominal=B + rng.normal(0.0, 5.0, B.shape),
                             options=SelfCalOptions(seed=s)).calibration
        X, Lm = simulate(rng, B, P0, POINTS, PAPER_BOX)
        res = trilaterate(cal, Lm, SIGMA)
        assert res.ok.all()
        e = res.points - (X - o) @ R.T
        d2.append(np.einsum("ki,ki->k", e, np.linalg.solve(res.covariance, e[..., None])[..., 0]))
        d2_noise.append(np.einsum("ki,ki->k", e, np.linalg.solve(res.covariance_noise,
                                                                 e[..., None])[..., 0]))
        k3.append(res.coverage_factor)
        nu.append(res.coverage_dof)
        ax_ok.append(np.abs(e) <= res.expanded_95)
        ax_ok_normal.append(np.abs(e) <= 1.96 * res.sigmas)
        chi.append(res.to_dict()["coverage"]["calibration_dof"])
    return {"d2": np.concatenate(d2), "k3": np.concatenate(k3),
            "d2_noise": np.concatenate(d2_noise), "nu": np.concatenate(nu),
            "axes": np.concatenate(ax_ok), "axes_normal": np.concatenate(ax_ok_normal),
            "calibration_dof": set(chi)}


def test_point_ellipsoids_with_combined_covariance_cover_95_percent(repeats):
    r = repeats
    assert r["calibration_dof"] == {11}
    # the effective dof lies between the calibration's (11) and infinity
    assert np.all(r["nu"] >= 11 - 1e-9) and np.all(np.isfinite(r["nu"]))
    assert np.all(r["k3"] > np.sqrt(stats.chi2.ppf(0.95, 3)))
    assert np.all(r["k3"] < np.sqrt(3 * stats.f.ppf(0.95, 3, 11)) + 1e-12)
    cov3 = float(np.mean(r["d2"] <= r["k3"] ** 2))
    axes = float(np.mean(r["axes"]))
    print(f"\ntrilateration 95 % coverage: ellipsoid {cov3:.4f}, per axis {axes:.4f}; "
          f"median point dof {np.median(r['nu']):.1f}")
    assert 0.93 <= cov3 <= 0.97
    assert 0.93 <= axes <= 0.97


def test_noise_only_covariance_under_covers(repeats):
    """Without the calibration's part the point covariance is far too small (the test would
    fail if the calibration covariance were not propagated)."""
    r = repeats
    cov_noise = float(np.mean(r["d2_noise"] <= stats.chi2.ppf(0.95, 3)))
    print(f"\ntrilateration coverage with the length-noise covariance only: {cov_noise:.4f}; "
          f"chi-square factor on the combined covariance: "
          f"{np.mean(r['d2'] <= stats.chi2.ppf(0.95, 3)):.4f}; normal per axis: "
          f"{np.mean(r['axes_normal']):.4f}")
    assert cov_noise < 0.85
