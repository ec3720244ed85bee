"""Geometry figures: PDOP of points seen from stations, and the geometry check over them."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from service.reports.checks.common import compare, not_applicable


def pdop_values(points: np.ndarray, stations: np.ndarray) -> np.ndarray:
    """PDOP = sqrt(trace((AᵀA)⁻¹)), rows of A the unit vectors from each point to the
    stations (dimensionless; inf where singular, NaN for non-finite points). Vectorised."""
    P = np.asarray(points, float)
    d = np.asarray(stations, float)[None, :, :] - P.reshape(-1, 1, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = d / np.linalg.norm(d, axis=-1, keepdims=True)
    M = np.einsum("kni,knj->kij", e, e)
    fin = np.isfinite(M).all(axis=(1, 2))
    M = np.where(fin[:, None, None], M, np.eye(3))
    det = np.linalg.det(M)
    good = fin & (det > 1e-12)
    inv = np.linalg.inv(np.where(good[:, None, None], M, np.eye(3)))
    val = np.where(good, np.sqrt(np.abs(np.trace(inv, axis1=1, axis2=2))), np.inf)
    val = np.where(fin, val, np.nan)
    return val.reshape(P.shape[:-1])


def geometry_check(values: np.ndarray | None, limit: float, *, what: str, missing: str,
                    title: str | None = None, plots: Sequence[str] = ("geometry",),
                    extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    if values is None or values.size == 0:
        return not_applicable("geometry", missing, comparison="<=", threshold=limit,
                              title=title)
    v = values[~np.isnan(values)]
    n_inf = int(np.sum(np.isinf(v)))
    fin = v[np.isfinite(v)]
    details = {"n_points": int(values.size), "n_singular": n_inf,
               "median": float(np.median(fin)) if fin.size else None,
               "min": float(fin.min()) if fin.size else None,
               "n_over": int(np.sum(v > limit)), **(extra or {})}
    if not v.size:
        return not_applicable("geometry", f"no {what} could be evaluated", comparison="<=",
                              threshold=limit, details=details, title=title)
    mx = float(v.max())
    return compare("geometry", mx if math.isfinite(mx) else None, limit, what=f"largest {what}",
                   details=details, plots=plots, title=title,
                   missing_reason=f"{n_inf} point(s) have singular geometry (infinite {what})")

