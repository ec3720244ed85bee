"""Measurement with a calibrated network: trilateration of many points at once.

Each point x solves min sum_i w_i (l_i + |P_0 - B_i| - |x - B_i|)^2 with the stations and
dead paths of a :class:`MultilaterationCalibration` (mm).  All points are solved together
(batched closed-form start + Gauss-Newton with 3x3 normal matrices), in chunks so memory
stays bounded; there is no Python loop over points.

Covariance of a point = length noise + calibration:

    Sigma_x = N^-1  +  S Sigma_q S^T,   N = sum_i w_i u_i u_i^T,
    S = dx/dq = -N^-1 sum_i w_i u_i (d c_i / d q)^T   (3, p)

with u_i = (x - B_i)/|x - B_i|, c_i = |x - B_i| - |P_0 - B_i| and q the calibration's
system parameters (d c_i/d B_i = u0_i - u_i, d c_i/d P_0 = -u0_i, u0_i the unit vector
from B_i to P_0).  The calibration's covariance (already s0^2-scaled) is used as stored.

Coverage (docs/DESIGN.md, "Coverage convention"): the length-noise part uses the a-priori
sigma (infinite dof); the calibration part carries the calibration's dof f.  Each point's
3-D region uses k^2 = 3 F(0.95; 3, nu) with the multivariate Welch-Satterthwaite dof
nu = 3 f / tr((Sigma_x^-1 S Sigma_q S^T)^2) (:func:`metrology.adjustment.coverage.
effective_dof`), each coordinate k = t(0.975; nu_i) with nu_i = f (Sigma_x,ii /
(S Sigma_q S^T)_ii)^2.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from metrology._json import jsonable
from metrology.adjustment.coverage import (
    METHOD,
    PROBABILITY,
    coverage_factors,
    effective_dof,
    region_radius,
)
from metrology.adjustment.schur import inv_sym3
from metrology.errors import DataError
from metrology.multilateration.calibration import MultilaterationCalibration
from metrology.multilateration.model import linear_trilateration

#: per-point status codes
POINT_STATUS = {
    0: "ok",
    1: "too few readings (a point needs at least 4 stations)",
    2: "no convergence",
    3: "singular geometry (directions to the stations coplanar)",
}


@dataclass(frozen=True, eq=False)
class TrilaterationResult:
    """Trilaterated points (mm) with covariances (mm^2).

    points (k, 3) (NaN where not ok), covariance (k, 3, 3) total, covariance_noise
    (k, 3, 3) from the length noise only, pdop (k,), status (k,) codes of
    :data:`POINT_STATUS`, ok (k,) bool, rms_residual (k,) mm (root mean square of the
    length residuals; 0 with exactly 3 unknowns fitted to 3 readings), n_used (k,)
    readings used, iterations of the batched Gauss-Newton.

    Coverage (95 %): coverage_dof (k,) effective dof of each point's 3-D covariance (inf:
    length noise only, or a calibration without an estimated variance factor),
    coverage_dof_axes (k, 3) per coordinate, calibration_dof the calibration's f (inf if
    not estimated or not included).  Derived: ``coverage_factor`` (k,) k_3d,
    ``expanded_95`` (k, 3) per-coordinate U = t sigma, ``radius_95`` (k,) largest
    semi-axis of the 95 % ellipsoid.
    """

    points: np.ndarray
    covariance: np.ndarray
    covariance_noise: np.ndarray
    pdop: np.ndarray
    status: np.ndarray
    rms_residual: np.ndarray
    n_used: np.ndarray
    iterations: int
    coverage_dof: np.ndarray | None = None
    coverage_dof_axes: np.ndarray | None = None
    calibration_dof: float = float("inf")

    @property
    def ok(self) -> np.ndarray:
        return self.status == 0

    @property
    def sigmas(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diagonal(self.covariance, axis1=1, axis2=2), 0, None))

    def _dof(self) -> tuple[np.ndarray, np.ndarray]:
        k = self.points.shape[0]
        d3 = self.coverage_dof if self.coverage_dof is not None else np.full(k, np.inf)
        da = (self.coverage_dof_axes if self.coverage_dof_axes is not None
              else np.full((k, 3), np.inf))
        return d3, da

    @property
    def coverage_factor(self) -> np.ndarray:
        """(k,) k of each point's 95 % ellipsoid: k^2 = 3 F(0.95; 3, coverage_dof)."""
        return np.where(self.ok, coverage_factors(PROBABILITY, 3, self._dof()[0]), np.nan)

    @property
    def expanded_95(self) -> np.ndarray:
        """(k, 3) per-coordinate expanded uncertainty t(0.975; nu_i) sigma_i, mm."""
        return coverage_factors(PROBABILITY, 1, self._dof()[1]) * self.sigmas

    @property
    def radius_95(self) -> np.ndarray:
        """(k,) largest semi-axis of each point's 95 % ellipsoid, mm (NaN where not ok)."""
        return region_radius(self.covariance, self.coverage_factor)

    def message(self, i: int) -> str:
        """Text of point i's status."""
        return POINT_STATUS[int(self.status[i])]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (NaN -> None); ``messages`` maps status codes to text."""
        return jsonable({
            "points": self.points, "covariance": self.covariance, "sigmas": self.sigmas,
            "pdop": self.pdop, "status": self.status, "ok": self.ok,
            "rms_residual": self.rms_residual, "n_used": self.n_used,
            "iterations": self.iterations,
            "messages": {str(k): v for k, v in POINT_STATUS.items()},
            "n_points": int(self.points.shape[0]), "n_ok": int(self.ok.sum()),
            "coverage": {"probability": PROBABILITY, "method": METHOD + "; point dof by "
                         "Welch-Satterthwaite (length noise a-priori, calibration with its "
                         "dof)", "calibration_dof": self.calibration_dof},
            "coverage_dof": np.where(self.ok, self._dof()[0], np.nan),
            "coverage_factor": self.coverage_factor, "expanded_95": self.expanded_95,
            "radius_95": self.radius_95,
        })


def _psd_factor(C: np.ndarray) -> np.ndarray:
    """F with F F^T = C for a symmetric PSD C (eigen-decomposition; rank-deficient ok)."""
    ev, V = np.linalg.eigh(0.5 * (C + C.T))
    keep = ev > 1e-15 * max(float(ev.max()), 1e-300)
    return V[:, keep] * np.sqrt(ev[keep])


def trilaterate(calibration: MultilaterationCalibration, lengths: np.ndarray,
                sigma: float | np.ndarray, *, include_calibration_covariance: bool = True,
                max_iterations: int = 10, tolerance: float = 1e-9, chunk: int = 16384
                ) -> TrilaterationResult:
    """Locate k points from relative lengths measured with a calibrated network.

    Parameters
    ----------
    calibration : the calibration version (stations, home, dead paths, covariance).
    lengths : (k, n) relative lengths l_i = |x - B_i| - |P_0 - B_i| in mm; NaN = missing.
    sigma : length standard deviation, mm: scalar, (n,) per station or (k, n).
    include_calibration_covariance : add the propagated calibration covariance.
    max_iterations, tolerance : Gauss-Newton limits (step below ``tolerance`` mm).
    chunk : points per batch (memory ~ chunk * n * 200 bytes).
    """
    B = np.asarray(calibration.stations, float)
    n = B.shape[0]
    L = np.asarray(lengths, dtype=float)
    if L.ndim == 1:
        L = L[None, :]
    if L.ndim != 2 or L.shape[1] != n:
        raise DataError(f"lengths must have shape (k, {n}), got {L.shape}", field="lengths",
                        reason="bad_shape")
    k = L.shape[0]
    sig = np.asarray(sigma, float)
    if sig.ndim == 0:
        sig = np.full(n, float(sig))
    if sig.shape not in ((n,), (k, n)) or not np.all(np.isfinite(sig) & (sig > 0)):
        raise DataError("sigma must be positive: a scalar, (n,) or (k, n)", field="sigma",
                        reason="bad_sigma")
    home = np.asarray(calibration.home, float)
    dead = np.asarray(calibration.dead_paths, float)
    F = None
    cols = None
    if include_calibration_covariance:
        cols = calibration.parameter_columns
        F = _psd_factor(np.asarray(calibration.covariance, float))
    u0 = (home - B) / np.linalg.norm(home - B, axis=1)[:, None]
    pts = np.full((k, 3), np.nan)
    cov = np.full((k, 3, 3), np.nan)
    covn = np.full((k, 3, 3), np.nan)
    status = np.zeros(k, dtype=np.int8)
    rms = np.full(k, np.nan)
    pd = np.full(k, np.nan)
    nused = np.zeros(k, dtype=np.int16)
    iters = 0
    for a in range(0, k, chunk):
        b = min(a + chunk, k)
        s_c = sig if sig.ndim == 1 else sig[a:b]
        out = _chunk(B, home, dead, u0, L[a:b], s_c, F, cols, max_iterations, tolerance)
        pts[a:b], cov[a:b], covn[a:b], status[a:b], rms[a:b], nused[a:b], it, pd[a:b] = out
        iters = max(iters, it)
    f_cal = calibration.coverage_dof if include_calibration_covariance else float("inf")
    dof3 = np.full(k, np.inf)
    dofa = np.full((k, 3), np.inf)
    good = status == 0
    if np.isfinite(f_cal) and good.any():
        Cc = cov[good] - covn[good]
        dof3[good] = effective_dof(cov[good], [(Cc, f_cal)])
        ct = np.diagonal(cov[good], axis1=1, axis2=2)
        cc = np.diagonal(Cc, axis1=1, axis2=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            dofa[good] = np.where(cc > 0, f_cal * (ct / np.where(cc > 0, cc, 1.0)) ** 2,
                                  np.inf)
    return TrilaterationResult(pts, cov, covn, pd, status, rms, nused, iters,
                               coverage_dof=dof3, coverage_dof_axes=dofa,
                               calibration_dof=float(f_cal))


def _sym3(a, b, c, d, e, f):
    """Stack the 6 unique elements (each (k,)) into symmetric (k, 3, 3)."""
    N = np.empty((a.shape[0], 3, 3))
    N[:, 0, 0], N[:, 0, 1], N[:, 0, 2] = a, b, c
    N[:, 1, 0], N[:, 1, 1], N[:, 1, 2] = b, d, e
    N[:, 2, 0], N[:, 2, 1], N[:, 2, 2] = c, e, f
    return N


def _normal(x, Bt, rho0, valid, w):
    """Residuals, unit vectors and 3x3 normal matrix in a station-major (n, c) layout,
    so that sums over stations are row additions (fast for small n)."""
    ux = x[None, :, 0] - Bt[0][:, None]
    uy = x[None, :, 1] - Bt[1][:, None]
    uz = x[None, :, 2] - Bt[2][:, None]
    dist = np.sqrt(ux * ux + uy * uy + uz * uz)
    inv = 1.0 / dist
    ux *= inv
    uy *= inv
    uz *= inv
    r = np.where(valid, rho0 - dist, 0.0)
    wx, wy, wz = w * ux, w * uy, w * uz
    N = _sym3((wx * ux).sum(0), (wx * uy).sum(0), (wx * uz).sum(0), (wy * uy).sum(0),
              (wy * uz).sum(0), (wz * uz).sum(0))
    g = np.stack([(wx * r).sum(0), (wy * r).sum(0), (wz * r).sum(0)], axis=1)
    return (ux, uy, uz), (wx, wy, wz), r, N, g


def _calibration_covariance(Ninv, wu, u, u0, F, cols, n):
    """S Sigma_q S^T per point, with S = dx/dq built parameter by parameter (SoA layout).

    a_i = N^-1 w_i u_i (3 components, each (n, c)); the sensitivity of x to parameter
    (station i, coordinate s) is -a_i (u0_i - u_i)_s, to home coordinate s it is
    sum_i a_i u0_{i,s}.  Then T = F^T S (F F^T = Sigma_q) and cov = T^T T.
    """
    wx, wy, wz = wu
    a = [wx * Ninv[:, 0, k] + wy * Ninv[:, 1, k] + wz * Ninv[:, 2, k] for k in range(3)]
    A = np.stack(a)  # (3, n, c)
    c = Ninv.shape[0]
    Sp = np.empty((len(cols), 3, c))
    for j, col in enumerate(cols):  # loop over the few parameters, not over points
        blk, crd = divmod(int(col), 3)
        if blk < n:
            Sp[j] = -A[:, blk, :] * (u0[blk, crd] - u[crd][blk])
        else:
            Sp[j] = np.tensordot(u0[:, crd], A, axes=(0, 1))
    T = (F.T @ Sp.reshape(len(cols), 3 * c)).reshape(-1, 3, c)
    t0, t1, t2 = T[:, 0, :], T[:, 1, :], T[:, 2, :]
    return _sym3((t0 * t0).sum(0), (t0 * t1).sum(0), (t0 * t2).sum(0), (t1 * t1).sum(0),
                 (t1 * t2).sum(0), (t2 * t2).sum(0))


def _chunk(B, home, dead, u0, L, sig, F, cols, max_iterations, tolerance):
    c, n = L.shape
    valid_cn = np.isfinite(L)
    x = linear_trilateration(B, np.where(valid_cn, L + dead, np.nan), home)  # (c, 3)
    valid = valid_cn.T  # (n, c) station-major
    sg = np.broadcast_to(sig, L.shape).T
    w = np.where(valid, 1.0 / sg ** 2, 0.0)
    rho0 = np.where(valid, L.T + dead[:, None], 0.0)
    count = valid.sum(axis=0)
    status = np.where(count >= 4, 0, 1).astype(np.int8)
    Bt = B.T
    it = 0
    conv = np.zeros(c, bool)
    for it in range(1, max_iterations + 1):  # noqa: B007 (iterations, not points)
        u, wu, r, N, g = _normal(x, Bt, rho0, valid, w)
        Ninv, _det = inv_sym3(N)
        dx = (Ninv @ g[:, :, None])[:, :, 0]
        dx = np.where(np.isfinite(dx), dx, 0.0)
        x = x + dx
        conv = np.abs(dx).max(axis=1) <= tolerance
        if conv[status == 0].all():
            break  # the last step was below tolerance: N, u are those of the solution
    if not conv[status == 0].all() or it == max_iterations:
        u, wu, r, N, g = _normal(x, Bt, rho0, valid, w)
        Ninv, _det = inv_sym3(N)
    else:
        r = r - (u[0] * dx[:, 0] + u[1] * dx[:, 1] + u[2] * dx[:, 2]) * valid
    ux, uy, uz = u
    wx, wy, wz = wu
    singular = ~np.isfinite(Ninv).all(axis=(1, 2))
    status = np.where((status == 0) & singular, 3, status)
    status = np.where((status == 0) & ~conv, 2, status)
    rms = np.sqrt(np.sum(r * r, axis=0) / np.maximum(count, 1))
    # PDOP from the unweighted direction matrix
    vx, vy, vz = ux * valid, uy * valid, uz * valid
    M = _sym3((vx * ux).sum(0), (vx * uy).sum(0), (vx * uz).sum(0), (vy * uy).sum(0),
              (vy * uz).sum(0), (vz * uz).sum(0))
    Minv, _ = inv_sym3(M)
    pd = np.sqrt(Minv[:, 0, 0] + Minv[:, 1, 1] + Minv[:, 2, 2])
    covn = Ninv
    covt = Ninv.copy()
    if F is not None:
        covt += _calibration_covariance(Ninv, (wx, wy, wz), (ux, uy, uz), u0, F, cols, n)
    bad = status != 0
    x[bad] = np.nan
    covt[bad] = np.nan
    covn[bad] = np.nan
    rms[bad] = np.nan
    pd = np.where(bad, np.nan, pd)
    return x, covt, covn, status, rms, count, it, pd
