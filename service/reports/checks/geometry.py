"""Geometry figures: PDOP of points seen from stations, the geometry check over them, and
the PDOP a result carries or implies (:func:`pdop_of`, :func:`pdop_of_points`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from service.reports.checks.common import arr, compare, not_applicable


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


def pdop_of(result: Mapping[str, Any], points_key: str) -> np.ndarray | None:
    """The result's PDOP, else computed at its ``points_key`` from its stations."""
    p = arr(result.get("pdop"), 1)
    if p is not None:
        return p
    st, pts = arr(result.get("stations"), 2), arr(result.get(points_key), 2)
    if st is None or pts is None:
        return None
    return pdop_values(pts, st)


def pdop_of_points(result: Mapping[str, Any], ctx: Mapping[str, Any]) -> np.ndarray | None:
    """The result's PDOP, else computed at its points from the stations of ``ctx``."""
    p = arr(result.get("pdop"), 1)
    if p is not None:
        return p
    st = arr(ctx.get("stations"), 2)
    pts = arr(result.get("points"), 2)
    if st is None or pts is None:
        return None
    return pdop_values(pts, st)

