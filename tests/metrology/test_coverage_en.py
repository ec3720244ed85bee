"""E_n at reference points uses the same coverage factors as the results (issue 10): with a
measured covariance scaled by an estimated variance factor of dof 11, E_n <= 1 at 95 % of
points (the chi-square factor would pass only ~90 %).  Service helper, pure numpy input."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.sessions import ReferencePoint
from service.usecases.runners.common import reference_checks


def _simulate(u_ref: float, n: int = 20000, f: int = 11, seed: int = 0):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, 3, 3)) * 0.01
    B = A @ A.transpose(0, 2, 1) + 1e-6 * np.eye(3)  # true measurement covariance
    truth = rng.uniform(-1000, 1000, (n, 3))
    err = np.einsum("kij,kj->ki", np.linalg.cholesky(B), rng.normal(size=(n, 3)))
    ref_err = rng.normal(0.0, u_ref, (n, 3)) if u_ref > 0 else 0.0
    s = rng.chisquare(f, n) / f  # the estimated variance factor of each point's covariance
    refs = [ReferencePoint(index=i, coordinates=tuple(truth[i] + (ref_err[i] if u_ref > 0
                                                                   else 0.0)),
                           uncertainty=max(u_ref, 1e-9)) for i in range(n)]
    return truth + err, s[:, None, None] * B, refs


@pytest.mark.parametrize("u_ref", [0.0, 0.01])
def test_en_with_finite_dof_has_95_percent_acceptance(u_ref):
    pts, cov, refs = _simulate(u_ref)
    checks = reference_checks(pts, cov, refs, 1.0, dof=11)
    en = np.array([c["en"] for c in checks])
    axes = np.array([c["en_axes"] for c in checks])
    assert 0.94 < np.mean(en <= 1.0) < 0.96
    assert 0.94 < np.mean(axes <= 1.0) < 0.96
    k = np.array([c["coverage_factor"] for c in checks])
    nu = np.array([c["dof"] for c in checks], float)
    assert np.all(k <= 3.2806 + 1e-4) and np.all(nu >= 11 - 1e-9)
    if u_ref == 0.0:
        assert np.allclose(k, 3.2806, atol=1e-3)


def test_en_with_chi_square_factor_would_under_cover_at_dof_11():
    pts, cov, refs = _simulate(0.0)
    checks = reference_checks(pts, cov, refs, 1.0)  # dof not given: chi-square factors
    en = np.array([c["en"] for c in checks])
    assert np.mean(en <= 1.0) < 0.93
    assert all(c["dof"] is None and abs(c["coverage_factor"] - 2.7955) < 1e-3 for c in checks)
