"""Orientation bundle adjustment: truth recovery within stated uncertainty, QA, datum, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from metrology.errors import DataError, GeometryError
from metrology.wmps import (
    ControlPoints,
    ScaleBars,
    WmpsCalibration,
    calibrate_orientation,
    position,
    rotation_to_vector,
)
from metrology.wmps.simulate import calibration_scenario, simulate_scans


def pose_error(cal: WmpsCalibration, truth) -> np.ndarray:
    """Truth minus estimate in the calibration's parameterisation (left rotation vector, T)."""
    e = []
    for a, b in zip(cal.transmitters, truth, strict=True):
        e += [*rotation_to_vector(b.R @ a.R.T), *(b.T - a.T)]
    return np.array(e)


def test_recovers_poses_within_stated_uncertainty() -> None:
    rng = np.random.default_rng(21)
    chi = []
    z = []
    for _ in range(30):
        sc = calibration_scenario(rng, n_transmitters=4, n_control=10, n_free=15)
        res = calibrate_orientation(sc.transmitters_nominal, sc.theta, sc.sigma,
                                    control=sc.control, data_snooping=False)
        assert res.converged and res.datum_type == "control_points"
        e = pose_error(res.calibration, sc.transmitters_true)
        C = res.calibration.covariance
        chi.append(e @ np.linalg.solve(C, e))
        z.append(e / np.sqrt(np.diag(C)))
        assert res.dof == res.n_observations - res.n_unknowns
    chi = np.array(chi)
    z = np.concatenate(z)
    print(f"\nnormalised pose errors: mean chi2/24 = {chi.mean() / 24:.3f}, "
          f"sd(z) = {z.std():.3f}, max|z| = {np.abs(z).max():.2f}")
    # 30 x chi2(24): the mean is 24 +- 1.3 (1 sd); s0^2 scaling adds a little spread
    assert 0.8 < chi.mean() / 24 < 1.2
    assert np.all(chi < stats.chi2.ppf(0.9999, 24))
    assert 0.85 < z.std() < 1.15


def test_quality_figures_and_round_trip() -> None:
    rng = np.random.default_rng(22)
    sc = calibration_scenario(rng, n_bars=5)
    res = calibrate_orientation(sc.transmitters_nominal, sc.theta, sc.sigma,
                                control=sc.control, scale_bars=sc.scale_bars)
    assert res.global_test.passed and 0.6 < res.variance_factor < 1.5
    # redundancy numbers sum to the degrees of freedom
    rsum = (np.nansum(res.angle_redundancy) + np.nansum(res.control_redundancy)
            + np.nansum(res.scale_redundancy))
    assert rsum == pytest.approx(res.dof, rel=1e-6)
    assert np.nanmax(np.abs(res.angle_w)) < res.critical_value
    assert res.critical_value == pytest.approx(stats.norm.ppf(1 - 0.0005))
    d = res.to_dict()
    json.dumps(d, allow_nan=False)
    cal = res.calibration
    s = json.dumps(cal.to_dict(), allow_nan=False)
    back = WmpsCalibration.from_dict(json.loads(s))
    assert back == cal
    np.testing.assert_array_equal(back.covariance, cal.covariance)
    for a, b in zip(back.transmitters, cal.transmitters, strict=True):
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.T, b.T)
        np.testing.assert_array_equal(a.planes, b.planes)
    assert back.parameter_names[:2] == ("T1.rot_x", "T1.rot_y")
    assert "control points" in back.datum


def test_scale_bar_only_fixes_first_transmitter() -> None:
    rng = np.random.default_rng(23)
    sc = calibration_scenario(rng, n_control=0, n_free=20, n_bars=10)
    nominal = [sc.transmitters_true[0], *sc.transmitters_nominal[1:]]
    res = calibrate_orientation(nominal, sc.theta, sc.sigma, scale_bars=sc.scale_bars)
    assert res.datum_type == "fixed_transmitter" and "T1 fixed" in res.datum
    cal = res.calibration
    assert cal.fixed == (0,)
    np.testing.assert_array_equal(cal.covariance[:6], 0.0)
    e = pose_error(cal, sc.transmitters_true)[6:]
    C = cal.covariance[6:, 6:]
    assert e @ np.linalg.solve(C, e) < stats.chi2.ppf(0.999, 18)


def test_bad_control_point_and_bad_angle_are_rejected() -> None:
    rng = np.random.default_rng(24)
    sc = calibration_scenario(rng, n_control=12, n_free=20)
    xyz = sc.control.xyz.copy()
    xyz[3, 2] += 0.5  # 25 sigma on one control coordinate
    control = ControlPoints(sc.control.receiver, xyz, sc.control.sigma)
    th = sc.theta.copy()
    th[15, 2, 1] += 30 * sc.sigma  # one gross angle
    res = calibrate_orientation(sc.transmitters_nominal, th, sc.sigma, control=control)
    kinds = {(r["kind"], r.get("receiver"), r.get("axis"), r.get("transmitter"), r.get("plane"))
             for r in res.rejected}
    assert ("control", 3, "z", None, None) in kinds
    assert ("angle", 15, None, "T3", 1) in kinds
    assert len(res.rejected) <= 3
    assert res.global_test.passed
    assert np.isnan(res.control_residuals[3, 2]) and np.isnan(res.angle_residuals[15, 2, 1])
    clean = calibrate_orientation(sc.transmitters_nominal, sc.theta, sc.sigma,
                                  control=sc.control)
    e = pose_error(res.calibration, sc.transmitters_true)
    e0 = pose_error(clean.calibration, sc.transmitters_true)
    C = res.calibration.covariance
    assert e @ np.linalg.solve(C, e) < stats.chi2.ppf(0.999, 24)
    assert np.abs(e - e0).max() < 0.5 * np.sqrt(np.diag(C)).max() * 10


def test_calibration_used_for_measurement_propagates_its_covariance() -> None:
    """Points measured with a calibration: covariance = angle noise + pose uncertainty, and
    over many calibrations the total covers the truth."""
    rng = np.random.default_rng(25)
    md, md_noise = [], []
    for _ in range(60):
        sc = calibration_scenario(rng, n_control=6, n_free=10, sigma_control=0.05)
        res = calibrate_orientation(sc.transmitters_nominal, sc.theta, sc.sigma,
                                    control=sc.control, scale_covariance=False)
        X = rng.uniform([1000, 1000, 300], [5000, 5000, 2500], (30, 3))
        th = simulate_scans(sc.transmitters_true, X, sc.sigma, rng)
        pr = position(res.calibration, th, method="angle-fixed", sigma=sc.sigma)
        assert pr.includes_calibration_covariance and np.all(pr.ok)
        e = pr.positions - X
        md.append(np.einsum("ki,kij,kj->k", e, np.linalg.inv(pr.covariance), e))
        md_noise.append(np.einsum("ki,kij,kj->k", e, np.linalg.inv(pr.covariance_noise), e))
        assert np.all(np.linalg.eigvalsh(pr.covariance - pr.covariance_noise) > -1e-12)
    cov = np.mean(np.concatenate(md) <= stats.chi2.ppf(0.95, 3))
    cov_noise = np.mean(np.concatenate(md_noise) <= stats.chi2.ppf(0.95, 3))
    print(f"\ncoverage with calibration covariance {cov:.3f}, noise only {cov_noise:.3f}")
    assert 0.93 <= cov <= 0.97  # 1800 points from 60 calibrations (correlated per calibration)
    assert cov_noise < cov - 0.05  # ignoring the calibration would be over-confident


def test_degenerate_inputs() -> None:
    rng = np.random.default_rng(26)
    sc = calibration_scenario(rng, n_control=6, n_free=10)
    nom = sc.transmitters_nominal
    with pytest.raises(GeometryError, match="no scale"):
        calibrate_orientation(nom, sc.theta, sc.sigma)
    two = ControlPoints(sc.control.receiver[:2], sc.control.xyz[:2], 0.02)
    with pytest.raises(GeometryError, match="non-collinear"):
        calibrate_orientation(nom, sc.theta, sc.sigma, control=two)
    line = ControlPoints(np.arange(3), np.array([[0, 0, 0], [1000, 0, 0], [2000.0, 0, 0]]),
                         0.02)
    with pytest.raises(GeometryError, match="non-collinear"):
        calibrate_orientation(nom, sc.theta, sc.sigma, control=line)
    th = sc.theta.copy()
    th[2:, 1] = np.nan  # transmitter 2 sees only two receivers
    with pytest.raises(GeometryError, match="T2 sees only 2"):
        calibrate_orientation(nom, th, sc.sigma, control=sc.control)
    th = sc.theta.copy()
    th[8, 1:] = np.nan  # a free receiver seen by one transmitter only
    with pytest.raises(DataError, match="fewer than 3 planes"):
        calibrate_orientation(nom, th, sc.sigma, control=sc.control)
    with pytest.raises(DataError, match="shape"):
        calibrate_orientation(nom, sc.theta[:, :3], sc.sigma, control=sc.control)
    with pytest.raises(DataError, match="sigma"):
        calibrate_orientation(nom, sc.theta, -1.0, control=sc.control)
    with pytest.raises(DataError, match="outside"):
        calibrate_orientation(nom, sc.theta, sc.sigma,
                              scale_bars=ScaleBars([0], [999], [1000.0], 0.01))
    with pytest.raises(DataError, match="itself"):
        ScaleBars([1], [1], [1000.0], 0.01)
