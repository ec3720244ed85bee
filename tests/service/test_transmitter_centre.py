"""The centre covariance of a wMPS transmitter against finite differences of c = -Rᵀ T
under the engine's left perturbation R = Exp([δ]×) R̂. The version report and stations.csv
both call this one function (service.registry.tables uses it directly)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from service.reports.checks.tables import transmitter_centre_cov


def _centre(R0, T0, p):
    R = Rotation.from_rotvec(p[:3]).as_matrix() @ R0
    return -R.T @ (T0 + p[3:])


def test_centre_covariance_matches_finite_differences():
    rng = np.random.default_rng(11)
    for _ in range(20):
        R0 = Rotation.random(random_state=rng).as_matrix()
        T0 = rng.uniform(-8000, 8000, 3)
        A = rng.normal(size=(6, 6)) * np.r_[1e-5, 1e-5, 1e-5, 0.02, 0.02, 0.02]
        C6 = A @ A.T
        h = 1e-7
        J = np.column_stack([(_centre(R0, T0, h * e) - _centre(R0, T0, -h * e)) / (2 * h)
                             for e in np.eye(6)])
        want = J @ C6 @ J.T
        got = transmitter_centre_cov(R0, T0, C6)
        assert np.allclose(got, want, rtol=1e-5, atol=1e-12), (got, want)
