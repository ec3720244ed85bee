"""Trilateration with a calibration: exactness, covariance vs scatter, propagation."""

from __future__ import annotations

import numpy as np
import pytest

from metrology.multilateration import MultilaterationCalibration, self_calibrate, trilaterate
from metrology.multilateration.simulate import (
    exact_lengths,
    paper_layout,
    perturb,
    random_targets,
    ring_layout,
)

SIGMA = 0.001


@pytest.fixture(scope="module")
def calib():
    rng = np.random.default_rng(77)
    S, H = paper_layout()
    T = random_targets(20, rng)
    L, _ = exact_lengths(S, H, T)
    L = L + SIGMA * rng.standard_normal(L.shape)
    return self_calibrate(L, SIGMA, nominal=perturb(S, 200, rng), home=perturb(H, 200, rng)
                          ).calibration


def test_exact_lengths_give_exact_points(calib):
    rng = np.random.default_rng(1)
    P = random_targets(1000, rng) @ np.eye(3)
    L, _ = exact_lengths(calib.stations, calib.home, P)
    res = trilaterate(calib, L, SIGMA)
    assert res.ok.all()
    assert np.max(np.abs(res.points - P)) < 1e-8
    assert np.max(res.rms_residual) < 1e-9


def test_noise_covariance_matches_scatter(calib):
    rng = np.random.default_rng(2)
    P = random_targets(5, rng)
    L, _ = exact_lengths(calib.stations, calib.home, P)
    reps = 4000
    Ln = np.repeat(L[None], reps, axis=0) + SIGMA * rng.standard_normal((reps, *L.shape))
    res = trilaterate(calib, Ln.reshape(-1, 4), SIGMA, include_calibration_covariance=False)
    pts = res.points.reshape(reps, 5, 3)
    scatter = pts.std(axis=0, ddof=1)
    pred = np.sqrt(np.diagonal(res.covariance_noise[:5], axis1=1, axis2=2))
    assert np.all(np.abs(scatter / pred - 1) < 0.08)
    assert np.allclose(res.covariance, res.covariance_noise)
    assert np.allclose(res.pdop[:5] * SIGMA, np.sqrt(np.trace(res.covariance_noise[:5],
                                                              axis1=1, axis2=2)))


def test_calibration_covariance_propagation_matches_finite_differences(calib):
    rng = np.random.default_rng(3)
    P = random_targets(3, rng)
    L, _ = exact_lengths(calib.stations, calib.home, P)
    res = trilaterate(calib, L, SIGMA)
    cols = calib.parameter_columns
    n = calib.n_stations
    q = np.concatenate([calib.stations.ravel(), calib.home])
    J = np.zeros((3, 3, len(cols)))
    h = 1e-4
    for a, c in enumerate(cols):  # perturb the calibration, keep the readings
        out = []
        for sgn in (1, -1):
            q2 = q.copy()
            q2[c] += sgn * h
            S2, H2 = q2[:3 * n].reshape(n, 3), q2[3 * n:]
            cal2 = MultilaterationCalibration(S2, H2, np.linalg.norm(H2 - S2, axis=1),
                                              calib.parameter_names, calib.covariance)
            out.append(trilaterate(cal2, L, SIGMA, include_calibration_covariance=False,
                                   tolerance=1e-12).points)
        J[:, :, a] = (out[0] - out[1]) / (2 * h)
    expected = J @ calib.covariance @ np.swapaxes(J, 1, 2)
    got = res.covariance - res.covariance_noise
    assert np.allclose(got, expected, rtol=1e-4, atol=1e-12)


def test_missing_readings_and_status(calib):
    rng = np.random.default_rng(4)
    S6 = ring_layout(6)
    cal6 = MultilaterationCalibration(S6, np.array([1500.0, 1500, 2000]),
                                      np.linalg.norm(np.array([1500.0, 1500, 2000]) - S6,
                                                     axis=1), ("x2",), np.zeros((1, 1)))
    P = random_targets(4, rng)
    L, _ = exact_lengths(cal6.stations, cal6.home, P)
    L[0, [1, 2]] = np.nan  # 4 readings left: fine
    L[1, [0, 2, 3]] = np.nan  # 3 readings: too few
    res = trilaterate(cal6, L, SIGMA, include_calibration_covariance=False)
    assert res.status.tolist() == [0, 1, 0, 0]
    assert res.message(1).startswith("too few")
    assert np.max(np.abs(res.points[[0, 2, 3]] - P[[0, 2, 3]])) < 1e-8
    assert np.isnan(res.points[1]).all()
    assert res.n_used.tolist() == [4, 3, 6, 6]
    d = res.to_dict()
    assert d["points"][1] == [None, None, None] and d["n_ok"] == 3
    # stations 0, 2, 3, 5 of the ring are coplanar (two antipodal pairs): two mirror
    # solutions, the point is flagged instead of guessed
    L2, _ = exact_lengths(cal6.stations, cal6.home, P[:1])
    L2[0, [1, 4]] = np.nan
    assert trilaterate(cal6, L2, SIGMA, include_calibration_covariance=False).status[0] == 3


def test_bad_shapes(calib):
    with pytest.raises(ValueError, match="shape"):
        trilaterate(calib, np.zeros((3, 5)), SIGMA)
