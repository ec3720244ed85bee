"""Coverage factors for expanded uncertainties and p-regions (numpy / scipy only).

Convention of the project (docs/DESIGN.md, "Coverage convention"): covariances are scaled
by the estimated variance factor s0^2 of their adjustment, which has f degrees of freedom.
For an estimate x of a d-dimensional quantity with s0^2-scaled covariance C,

    (x - x_true)^T C^-1 (x - x_true) / d  ~  F(d, f),

so the p-region {x: d^2(x) <= k^2} uses k^2 = d F(p; d, f); for d = 1 this is the two-sided
Student factor k = t((1 + p)/2; f).  A covariance whose variance factor is known (a-priori,
f = infinity) uses the chi-square limit k^2 = chi^2(p; d) (d = 1: the normal quantile).

A covariance that adds parts of different dof (e.g. a trilaterated point: a-priori length
noise, f = infinity, plus the propagated calibration covariance with the calibration's f)
gets an effective dof (:func:`effective_dof`): the multivariate Welch-Satterthwaite formula

    nu_eff = d / sum_k tr((C^-1 C_k)^2) / f_k,

which for d = 1 is the classical 1/nu = sum_k (u_k^2 / u^2)^2 / f_k and, for d > 1, matches
the mean of d^2(x) under the estimated scale to that of d F(d, nu_eff) (to first order in
1/f).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from functools import lru_cache
from typing import Any

import numpy as np
from scipy import special

#: coverage probability of every expanded uncertainty and region the service reports
PROBABILITY = 0.95

#: how the factors are computed (stated in results and reports)
METHOD = ("s0^2-scaled covariance; k^2 = d F(p; d, dof) for a d-dimensional region "
          "(d = 1: Student t(dof)); chi-square / normal when dof is infinite (a-priori "
          "variance factor)")


def _is_infinite(dof: Any) -> bool:
    return dof is None or (isinstance(dof, float | int | np.floating | np.integer)
                           and not math.isfinite(float(dof)))


@lru_cache(maxsize=1024)
def _factor(p: float, d: int, dof: float) -> float:
    if not 0.0 < p < 1.0:
        raise ValueError(f"coverage probability must be in (0, 1), got {p}")
    if d < 1:
        raise ValueError(f"dimension must be >= 1, got {d}")
    if math.isinf(dof):
        if d == 1:
            return float(special.ndtri(0.5 + p / 2))
        return math.sqrt(float(special.chdtri(d, 1.0 - p)))
    if not dof > 0:
        raise ValueError(f"degrees of freedom must be > 0 (or None / inf), got {dof}")
    if d == 1:
        return float(special.stdtrit(dof, 0.5 + p / 2))
    return math.sqrt(d * float(special.fdtri(d, dof, p)))


def coverage_factor(p: float = PROBABILITY, d: int = 1, dof: float | None = None) -> float:
    """Coverage factor k of a p-region of a d-dimensional estimate whose covariance was
    scaled by a variance factor with ``dof`` degrees of freedom.

    k^2 = d F(p; d, dof) (d = 1: k = t((1 + p)/2; dof)); ``dof`` None / inf gives the
    chi-square (normal) factor.  Examples at p = 0.95: d = 3, dof = 11 -> 3.282;
    dof = inf -> 2.796; d = 1, dof = 11 -> 2.201.
    """
    f = math.inf if _is_infinite(dof) else float(dof)  # type: ignore[arg-type]
    return _factor(float(p), int(d), f)


def coverage_factors(p: float, d: int, dof: np.ndarray | float | None) -> np.ndarray:
    """:func:`coverage_factor` element-wise over an array of dof (NaN / inf -> chi-square,
    dof <= 0 -> NaN)."""
    f = np.atleast_1d(np.asarray(np.inf if dof is None else dof, float))
    out = np.full(f.shape, np.nan)
    inf = ~np.isfinite(f)
    out[inf] = coverage_factor(p, d, None)
    ok = np.isfinite(f) & (f > 0)
    if ok.any():
        if d == 1:
            out[ok] = special.stdtrit(f[ok], 0.5 + p / 2)
        else:
            out[ok] = np.sqrt(d * special.fdtri(d, f[ok], p))
    return out.reshape(np.shape(dof)) if dof is not None else out[0]


def coverage_dof(variance_factor: float | None, dof: float | None) -> float:
    """The dof that goes with a covariance: ``dof`` when it was scaled by an estimated
    variance factor (finite s0^2 and dof > 0), else infinity (a-priori covariance)."""
    if dof is None or variance_factor is None:
        return math.inf
    vf, f = float(variance_factor), float(dof)
    return f if (math.isfinite(vf) and math.isfinite(f) and f > 0) else math.inf


def welch_satterthwaite(variances: Iterable[float], dofs: Iterable[float | None]) -> float:
    """Effective dof of u^2 = sum u_k^2 (1-D): u^4 / sum (u_k^4 / f_k); inf parts add 0."""
    v = np.asarray(list(variances), float)
    f = np.asarray([math.inf if _is_infinite(x) else float(x) for x in dofs], float)
    total = float(v.sum())
    den = float(np.sum(np.where(np.isfinite(f), v ** 2 / np.where(np.isfinite(f), f, 1.0),
                                0.0)))
    return math.inf if den <= 0 else total ** 2 / den


def effective_dof(total: np.ndarray, parts: Iterable[tuple[np.ndarray, float | None]]
                  ) -> np.ndarray | float:
    """Multivariate Welch-Satterthwaite dof of total = sum of covariance parts.

    total : (..., d, d) the combined covariance; parts : (C_k (..., d, d), f_k) pairs, those
    with f_k None / inf contribute nothing.  nu = d / sum_k tr((total^-1 C_k)^2) / f_k
    (inf when no part has finite dof; a singular total uses its pseudo-inverse).
    """
    C = np.asarray(total, float)
    d = C.shape[-1]
    den = np.zeros(C.shape[:-2])
    Cinv = None
    for Ck, fk in parts:
        if _is_infinite(fk):
            continue
        if not float(fk) > 0:
            raise ValueError(f"degrees of freedom must be > 0, got {fk}")
        Ck = np.asarray(Ck, float)
        if Cinv is None:
            try:
                M = np.linalg.solve(C, Ck)
            except np.linalg.LinAlgError:
                Cinv = np.linalg.pinv(C, hermitian=True)
        if Cinv is not None:
            M = Cinv @ Ck
        den = den + np.einsum("...ij,...ji->...", M, M) / float(fk)
    with np.errstate(divide="ignore", invalid="ignore"):
        nu = np.where(den > 0, d / np.where(den > 0, den, 1.0), np.inf)
    return float(nu) if nu.ndim == 0 else nu


def mahalanobis2(e: np.ndarray, C: np.ndarray) -> np.ndarray:
    """e^T C^-1 e over the last axes (e (..., d), C (..., d, d))."""
    e = np.asarray(e, float)
    x = np.linalg.solve(np.asarray(C, float), e[..., None])[..., 0]
    return np.einsum("...i,...i->...", e, x)


def region_radius(C: np.ndarray, k: np.ndarray | float) -> np.ndarray:
    """Largest semi-axis k sqrt(lambda_max(C)) of the region d^2 <= k^2 (C (..., d, d));
    NaN where C is not finite."""
    C = np.asarray(C, float)
    out = np.full(C.shape[:-2], np.nan)
    ok = np.isfinite(C).all(axis=(-2, -1))
    if ok.any():
        lam = np.linalg.eigvalsh(C[ok])[..., -1]
        out[ok] = np.sqrt(np.clip(lam, 0.0, None))
    return np.asarray(k) * out


def coverage_summary(dof: float | None, p: float = PROBABILITY) -> dict[str, Any]:
    """What a result states about its coverage: probability, dof (None = infinite),
    method and the factors for 1-, 2- and 3-dimensional regions."""
    f = None if _is_infinite(dof) or not float(dof) > 0 else float(dof)  # type: ignore[arg-type]
    return {"probability": float(p), "dof": None if f is None else (int(f) if f == int(f)
                                                                     else f),
            "method": METHOD if f is not None else
            "a-priori covariance (variance factor not estimated): chi-square / normal "
            "factors",
            "k_1d": coverage_factor(p, 1, f), "k_2d": coverage_factor(p, 2, f),
            "k_3d": coverage_factor(p, 3, f)}
