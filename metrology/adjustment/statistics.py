"""Least-squares quality statistics shared by every adjustment.

Conventions: residuals v = observed - computed, a-priori standard deviations
sigma (same unit as v), weights w = 1 / sigma^2. The a-posteriori variance
factor is s0^2 = v^T W v / dof (dimensionless; 1 when the a-priori sigmas are right).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from scipy import special


@dataclass(frozen=True)
class GlobalTest:
    """Two-sided chi-square test of the a-posteriori variance factor.

    H0: E[s0^2] = 1, i.e. the a-priori sigmas describe the data.
    ``statistic`` = v^T W v follows chi^2(dof) under H0.
    """

    variance_factor: float  # s0^2, dimensionless
    dof: int
    statistic: float  # v^T W v
    lower: float  # chi^2 quantile alpha/2
    upper: float  # chi^2 quantile 1 - alpha/2
    alpha: float
    passed: bool

    def to_dict(self) -> dict[str, Any]:
        """The test's figures by field name (plain Python values; NaN is kept)."""
        return {"variance_factor": self.variance_factor, "dof": self.dof,
                "statistic": self.statistic, "lower": self.lower, "upper": self.upper,
                "alpha": self.alpha, "passed": self.passed}


def global_test(vtpv: float, dof: int, alpha: float = 0.05) -> GlobalTest:
    """Chi-square test of v^T W v against dof degrees of freedom at level ``alpha``."""
    if dof <= 0:
        return GlobalTest(float("nan"), int(dof), float(vtpv), float("nan"), float("nan"),
                          alpha, False)
    lo, hi = _chi2_bounds(int(dof), float(alpha))
    return GlobalTest(float(vtpv / dof), int(dof), float(vtpv), lo, hi, alpha,
                      bool(lo <= vtpv <= hi))


@lru_cache(maxsize=256)
def _chi2_bounds(dof: int, alpha: float) -> tuple[float, float]:
    """chi^2(dof) quantiles alpha/2 and 1 - alpha/2 (scipy.stats.chi2.ppf evaluates the
    same ``chdtri``; called directly and cached because the wrapper costs ~0.1 ms)."""
    return (float(special.chdtri(dof, 1.0 - alpha / 2)),
            float(special.chdtri(dof, alpha / 2)))


def baarda_critical(alpha: float = 0.001) -> float:
    """Critical value of Baarda's w-test (two-sided normal quantile) for level ``alpha``."""
    return _norm_quantile(1.0 - float(alpha) / 2)


@lru_cache(maxsize=256)
def _norm_quantile(q: float) -> float:
    return float(special.ndtri(q))


def standardised_residuals(v: np.ndarray, sigma: np.ndarray, redundancy: np.ndarray
                           ) -> np.ndarray:
    """Baarda's w = v / (sigma * sqrt(r)) with a-priori sigma and redundancy numbers r.

    Observations with r <= 1e-10 (uncontrolled) get NaN: no test is possible there.
    """
    v = np.asarray(v, float)
    r = np.asarray(redundancy, float)
    out = np.full(v.shape, np.nan)
    ok = r > 1e-10
    out[ok] = v[ok] / (np.broadcast_to(sigma, v.shape)[ok] * np.sqrt(r[ok]))
    return out


def redundancy_numbers(hat_diag: np.ndarray) -> np.ndarray:
    """r_i = 1 - h_i, h_i the diagonal of W^(1/2) J N^-1 J^T W^(1/2); clipped to [0, 1]."""
    return np.clip(1.0 - np.asarray(hat_diag, float), 0.0, 1.0)
