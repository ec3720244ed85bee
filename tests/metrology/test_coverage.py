"""Coverage factors (metrology.adjustment.coverage): F / Student t at finite dof, chi-square at
infinite dof, and the Welch-Satterthwaite effective dof of a sum of covariances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from metrology.adjustment.coverage import (
    coverage_dof,
    coverage_factor,
    coverage_factors,
    coverage_summary,
    effective_dof,
    mahalanobis2,
    region_radius,
    welch_satterthwaite,
)


def test_factors_are_F_and_t_at_finite_dof_and_chi_square_at_infinity():
    assert coverage_factor(0.95, 3, 11) == pytest.approx(3.2806, abs=1e-4)  # DESIGN: 3.28
    assert coverage_factor(0.95, 3, 11) == pytest.approx(math.sqrt(3 * stats.f.ppf(0.95, 3, 11)))
    assert coverage_factor(0.95, 2, 8) == pytest.approx(math.sqrt(2 * stats.f.ppf(0.95, 2, 8)))
    assert coverage_factor(0.95, 1, 11) == pytest.approx(stats.t.ppf(0.975, 11))
    assert coverage_factor(0.95, 3, None) == pytest.approx(math.sqrt(stats.chi2.ppf(0.95, 3)))
    assert coverage_factor(0.95, 3, math.inf) == pytest.approx(2.7955, abs=1e-4)
    assert coverage_factor(0.95, 1) == pytest.approx(1.959964, abs=1e-6)
    assert coverage_factor(0.99, 2, 1e9) == pytest.approx(math.sqrt(stats.chi2.ppf(0.99, 2)),
                                                          rel=1e-6)
    with pytest.raises(ValueError):
        coverage_factor(0.95, 3, 0)
    with pytest.raises(ValueError):
        coverage_factor(1.2, 3, 5)


def test_vectorised_factors_match_the_scalar_ones():
    f = np.array([3.0, 11.0, 165.0, np.inf, np.nan])
    k = coverage_factors(0.95, 3, f)
    assert np.allclose(k[:4], [coverage_factor(0.95, 3, x) for x in f[:4]])
    assert k[4] == pytest.approx(coverage_factor(0.95, 3, None))
    assert np.allclose(coverage_factors(0.95, 1, f[:3]), stats.t.ppf(0.975, f[:3]))
    assert float(coverage_factors(0.95, 1, 11.0)) == pytest.approx(stats.t.ppf(0.975, 11))


def test_coverage_dof_and_summary():
    assert coverage_dof(1.3, 11) == 11
    assert coverage_dof(float("nan"), 0) == math.inf  # no redundancy: a-priori covariance
    assert coverage_dof(1.0, 0) == math.inf
    s = coverage_summary(11)
    assert s["dof"] == 11 and s["probability"] == 0.95 and "F(p; d, dof)" in s["method"]
    assert s["k_3d"] == pytest.approx(3.2806, abs=1e-4)
    a = coverage_summary(None)
    assert a["dof"] is None and a["k_3d"] == pytest.approx(2.7955, abs=1e-4)


def test_welch_satterthwaite_1d_and_multivariate_agree():
    assert welch_satterthwaite([1.0, 1.0], [None, 10]) == pytest.approx(40.0)
    assert welch_satterthwaite([1.0], [None]) == math.inf
    C = np.array([[2.0]])
    assert effective_dof(C, [(np.array([[1.0]]), 10)]) == pytest.approx(40.0)
    # isotropic: nu = f (tr C / tr C_k)^2 as in 1-D
    assert effective_dof(2 * np.eye(3), [(np.eye(3), 10)]) == pytest.approx(40.0)
    assert effective_dof(np.eye(3), [(np.eye(3), None)]) == math.inf
    assert effective_dof(np.eye(3), [(np.eye(3), 11)]) == pytest.approx(11.0)
    batched = effective_dof(np.stack([2 * np.eye(3), np.eye(3)]),
                            [(np.stack([np.eye(3), np.eye(3)]), 10)])
    assert np.allclose(batched, [40.0, 10.0])


def test_effective_dof_gives_95_percent_for_a_known_plus_estimated_covariance():
    """e = a + b with a ~ N(0, A) (A known) and b ~ N(0, B) where only s B is known,
    s ~ chi^2(f)/f: the region with k^2 = 3 F(0.95; 3, nu_eff) covers 95 %, chi-square not."""
    rng = np.random.default_rng(3)
    n, f = 200_000, 6
    M = rng.normal(size=(3, 3))
    A = M @ M.T + 0.3 * np.eye(3)
    Q = rng.normal(size=(3, 3))
    B = 1.5 * (Q @ Q.T + 0.3 * np.eye(3))
    e = (rng.multivariate_normal(np.zeros(3), A, n) + rng.multivariate_normal(np.zeros(3), B, n))
    s = rng.chisquare(f, n) / f
    Chat = A[None] + s[:, None, None] * B[None]
    nu = effective_dof(Chat, [(s[:, None, None] * B[None], f)])
    assert np.all((nu >= f) & (nu < np.inf))
    d2 = mahalanobis2(e, Chat)
    cov = np.mean(d2 <= coverage_factors(0.95, 3, nu) ** 2)
    assert 0.94 <= cov <= 0.96, cov
    assert np.mean(d2 <= stats.chi2.ppf(0.95, 3)) < 0.935


def test_region_radius_is_the_largest_semi_axis():
    C = np.diag([4.0, 1.0, 9.0])
    assert float(region_radius(C, 2.0)) == pytest.approx(6.0)
    out = region_radius(np.stack([C, np.full((3, 3), np.nan)]), 1.0)
    assert out[0] == pytest.approx(3.0) and np.isnan(out[1])
