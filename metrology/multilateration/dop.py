"""Position dilution of precision (PDOP) of a multilateration network.

For a point T and stations B_i, A has the unit rows e_i = (B_i - T)/|B_i - T| and
PDOP = sqrt(trace((A^T A)^-1)) (dimensionless): the ratio of the point's 3-D standard
uncertainty to the single-length standard uncertainty for equal, uncorrelated length
noise.  It depends only on the directions from T to the stations.  Coordinates in mm
(any unit: PDOP is scale-free).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq


def _as_points(points: np.ndarray) -> np.ndarray:
    P = np.asarray(points, dtype=float)
    if P.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {P.shape}")
    return P


def pdop(points: np.ndarray, stations: np.ndarray, mask: np.ndarray | None = None
         ) -> np.ndarray:
    """PDOP of each point (vectorised over any leading shape).

    Parameters
    ----------
    points : (..., 3) mm.
    stations : (n, 3) mm, n >= 3.
    mask : optional (..., n) bool, True where station i sees the point (default all).

    Returns
    -------
    (...,) PDOP; ``inf`` where A^T A is singular (fewer than 3 usable directions or
    all directions coplanar), NaN where a point coincides with a station.
    """
    P = _as_points(points)
    B = np.asarray(stations, dtype=float)
    d = B[None, :, :] - P.reshape(-1, 1, 3)  # (k, n, 3)
    rho = np.sqrt(np.einsum("kni,kni->kn", d, d))
    with np.errstate(invalid="ignore", divide="ignore"):
        e = d / rho[..., None]
    if mask is not None:
        mk = np.asarray(mask, bool).reshape(-1, B.shape[0])
        e = np.where(mk[..., None], e, 0.0)
    M = np.einsum("kni,knj->kij", e, e)
    a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    dd, ee, f = M[:, 1, 1], M[:, 1, 2], M[:, 2, 2]
    cof = (dd * f - ee * ee) + (a * f - c * c) + (a * dd - b * b)  # trace(adj M)
    det = a * (dd * f - ee * ee) - b * (b * f - c * ee) + c * (b * ee - c * dd)
    with np.errstate(invalid="ignore", divide="ignore"):
        val = np.where(det > 1e-12, np.sqrt(np.abs(cof / np.where(det > 0, det, 1.0))), np.inf)
    val = np.where(np.isfinite(rho).all(-1) & (rho > 0).all(-1), val, np.nan)
    return val.reshape(P.shape[:-1])


@dataclass(frozen=True)
class PdopGrid:
    """PDOP sampled on a rectilinear grid: ``values[i, j, k]`` at (x[i], y[j], z[k]), mm."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    values: np.ndarray

    def to_dict(self) -> dict:
        from metrology._json import jsonable

        return jsonable({"x": self.x, "y": self.y, "z": self.z, "values": self.values})


def pdop_grid(stations: np.ndarray, x: np.ndarray | float | None = None,
              y: np.ndarray | float | None = None, z: np.ndarray | float | None = None, *,
              box: tuple[np.ndarray, np.ndarray] | None = None,
              shape: tuple[int, int, int] = (21, 21, 21)) -> PdopGrid:
    """PDOP on a grid given by axis arrays (scalars give a plane or line) or a box.

    Either pass ``x``, ``y``, ``z`` (1-D arrays or scalars, mm) or ``box=(lo, hi)``
    (each (3,), mm) with ``shape`` samples per axis (endpoints included).
    """
    if box is not None:
        lo, hi = (np.asarray(v, float) for v in box)
        axes = [np.linspace(lo[i], hi[i], shape[i]) for i in range(3)]
    else:
        if x is None or y is None or z is None:
            raise ValueError("give x, y and z axes, or box=(lo, hi)")
        axes = [np.atleast_1d(np.asarray(v, float)) for v in (x, y, z)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    vals = pdop(np.stack([X, Y, Z], axis=-1), stations)
    return PdopGrid(axes[0], axes[1], axes[2], vals)


@dataclass(frozen=True)
class AxisZone:
    """Intervals of the line origin + t*direction where PDOP <= threshold (t in units of
    |direction|). ``interval`` is the one containing the best point ``t_min``."""

    intervals: list[tuple[float, float]]
    interval: tuple[float, float]
    t_min: float
    pdop_min: float
    threshold: float


def optimal_zone_on_axis(stations: np.ndarray, threshold: float | None = None, *,
                         origin: np.ndarray = (0.0, 0.0, 0.0),
                         direction: np.ndarray = (0.0, 0.0, 1.0),
                         t_range: tuple[float, float] = (-2.0, 2.0), samples: int = 4001,
                         merge_tolerance: float = 1e-4) -> AxisZone:
    """Zone of the axis where PDOP <= ``threshold``, edges refined by Brent's method.

    ``threshold`` None uses the largest interior local maximum of the PDOP curve between
    its two lowest minima (the paper's definition: PDOP below the local maximum 1.5275
    at z = 1/3 for the unit-sphere layout). Neighbouring intervals are merged when the
    PDOP between them exceeds the threshold by at most ``merge_tolerance`` (relative),
    so a threshold rounded just below a local maximum (1.5275 < 1.527525...) still gives
    one zone.
    """
    o = np.asarray(origin, float)
    dvec = np.asarray(direction, float)
    t = np.linspace(t_range[0], t_range[1], samples)
    f = pdop(o + t[:, None] * dvec, stations)
    f = np.where(np.isfinite(f), f, np.inf)
    imin = int(np.argmin(f))
    if threshold is None:
        minima = np.flatnonzero((f[1:-1] < f[:-2]) & (f[1:-1] <= f[2:])) + 1
        if minima.size < 2:
            raise ValueError("PDOP has fewer than two minima on the axis: give a threshold")
        lo, hi = np.sort(minima[np.argsort(f[minima])[:2]])
        k = lo + int(np.argmax(f[lo:hi + 1]))
        threshold = _refine_max(lambda s: float(pdop(o + s * dvec, stations)),
                                t[max(k - 1, 0)], t[min(k + 1, samples - 1)]) * (1 + 1e-12)
    g = f - threshold
    inside = g <= 0
    intervals: list[tuple[float, float]] = []
    i = 0

    def fun(s: float) -> float:
        v = float(pdop(o + s * dvec, stations))
        return (v if np.isfinite(v) else 1e300) - threshold
    while i < samples:
        if not inside[i]:
            i += 1
            continue
        j = i
        while j + 1 < samples and inside[j + 1]:
            j += 1
        a = t[i] if i == 0 else brentq(fun, t[i - 1], t[i], xtol=1e-13)
        b = t[j] if j == samples - 1 else brentq(fun, t[j], t[j + 1], xtol=1e-13)
        intervals.append((float(a), float(b)))
        i = j + 1
    merged: list[tuple[float, float]] = []
    for a, b in intervals:
        if merged and _gap_peak(fun, merged[-1][1], a) <= merge_tolerance * threshold:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    tm = float(t[imin])
    zone = next((iv for iv in merged if iv[0] <= tm <= iv[1]), merged[0] if merged else (tm, tm))
    return AxisZone(merged, zone, tm, float(f[imin]), float(threshold))


def _gap_peak(fun, a: float, b: float) -> float:
    """Largest value of ``fun`` (PDOP - threshold) on [a, b]."""
    return _refine_max(fun, a, b)


def _refine_max(fun, a: float, b: float) -> float:
    from scipy.optimize import minimize_scalar

    res = minimize_scalar(lambda s: -fun(s), bounds=(a, b), method="bounded",
                          options={"xatol": 1e-12})
    return float(-res.fun)


@dataclass(frozen=True)
class Zone:
    """Region of a grid where PDOP <= threshold: ``mask`` over the grid, its bounding box
    ``lower``/``upper`` (3,) mm (NaN if empty), and the fraction of grid nodes inside."""

    grid: PdopGrid
    mask: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    fraction: float
    threshold: float


def optimal_zone(stations: np.ndarray, threshold: float, grid: PdopGrid | None = None, *,
                 box: tuple[np.ndarray, np.ndarray] | None = None,
                 shape: tuple[int, int, int] = (41, 41, 41)) -> Zone:
    """Grid nodes with PDOP <= ``threshold`` and their extents (from ``grid`` or a box)."""
    if grid is None:
        if box is None:
            raise ValueError("give a PdopGrid or a box")
        grid = pdop_grid(stations, box=box, shape=shape)
    mask = np.isfinite(grid.values) & (grid.values <= threshold)
    lower = np.full(3, np.nan)
    upper = np.full(3, np.nan)
    if mask.any():
        for ax, arr in enumerate((grid.x, grid.y, grid.z)):
            other = tuple(k for k in range(3) if k != ax)
            hit = mask.any(axis=other)
            lower[ax] = arr[hit].min()
            upper[ax] = arr[hit].max()
    return Zone(grid, mask, lower, upper, float(mask.mean()), float(threshold))
