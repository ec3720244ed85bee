"""Batched positioning of many wMPS receivers from scan angles.

Every point is an independent 3-unknown least-squares problem; all points are solved at once
(3x3 normal equations per point, batched in numpy; no Python loop over points).

Methods (``position(..., method=...)``):

* ``"linear"``: the paper's eq. (2), ``A x = b`` with rows ``[a b c] R_z(theta) R`` and
  ``b = -[a b c] R_z(theta) T - d``, ``x = (A^T A)^-1 A^T b`` (also the start of the others).
  To first order it is the angle-domain estimator with weights ``D^2`` (D = dF/dtheta, the
  lever arm), which is how its covariance and residual statistics are computed.
* ``"angle"``: angle-domain Gauss-Newton, ``min sum (theta_obs - theta_hat(X))^2``.
* ``"angle-fixed"``: the same with fixed per-plane weights ``1 / sigma^2`` (``sigma`` scalar,
  (t, 2) or (k, t, 2) rad).
* ``"angle-dynamic"``: weights ``1 / sigma^2`` from reference receivers
  (:class:`~metrology.wmps.weights.ReferenceField`, rule ``"nearest"`` or ``"idw"``), looked up
  at the linear solution (regions are metres wide; the linear point is sub-mm).

Covariance of a point (mm^2, global frame): ``N^-1 (J^T W Sigma W J) N^-1`` with
``N = J^T W J``, J the angle Jacobian (rad/mm), W the estimation weights and Sigma the angle
noise model (equal to ``N^-1`` when ``W = Sigma^-1``), plus, when the transmitters come from a
:class:`~metrology.wmps.calibration.WmpsCalibration`, ``S C_pose S^T`` with the sensitivity
``S = -N^-1 J^T W B`` of the point to the pose parameters (B = d theta_hat / d pose).

Geometry figure (PDOP analogue, dimensionless): ``sqrt(trace((G^T G)^-1))`` where the rows of
G are the angle-Jacobian rows scaled by their lever arm ``D / |n|``, i.e. the unit normals of
the used planes through the point (global frame). It is the position standard deviation in mm
per 1 mm of noise along every plane's normal at the receiver (sigma_theta * lever arm), and,
like PDOP, depends only on the directions of the planes (their intersection angles).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy import stats

from metrology._json import jsonable
from metrology.adjustment.statistics import baarda_critical
from metrology.errors import DataError
from metrology.wmps._linalg import inv3_sym
from metrology.wmps.calibration import WmpsCalibration
from metrology.wmps.model import (
    ModelEval,
    Transmitter,
    affine_maps,
    evaluate,
    stack_transmitters,
    wrap_2pi,
    wrap_pi,
)
from metrology.wmps.weights import ReferenceField, WeightRule

__all__ = ["METHODS", "STATUSES", "PositionResult", "position"]

Method = Literal["linear", "angle", "angle-fixed", "angle-dynamic"]
METHODS: tuple[str, ...] = ("linear", "angle", "angle-fixed", "angle-dynamic")
STATUSES: tuple[str, ...] = ("ok", "too_few_planes", "parallel_planes", "no_convergence")


@dataclass(frozen=True, eq=False)
class PositionResult:
    """Per-point results of :func:`position` (k points, t transmitters, 2 planes each).

    positions (k, 3) mm, global; NaN unless status == "ok".
    covariance (k, 3, 3) mm^2: total (angle noise + calibration, if any).
    covariance_noise (k, 3, 3) mm^2: angle noise only.
    status (k,): "ok" | "too_few_planes" (< min_planes planes, i.e. < 2 transmitters) |
        "parallel_planes" (plane normals (near) rank-deficient: condition > max_condition) |
        "no_convergence" (no converged or no reachable solution).
    n_planes (k,): planes used (after rejection). geometry (k,): PDOP analogue (module doc).
    condition (k,): Frobenius condition number ``||G||_F ||G^+||_F`` of the unit-normal
        matrix G (>= its 2-norm condition, at most sqrt(3) times it); equals
        ``sqrt(n_planes) * geometry``.
    residuals (k, t, 2) rad, observed - computed, NaN where not used.
    standardised (k, t, 2): Baarda w = v / (sigma sqrt(r)); redundancy (k, t, 2): r.
    sigma (k, t, 2) rad: angle noise model used for the covariance and the tests.
    weights (k, t, 2) rad^-2: estimation weights used (0 = not used).
    used, rejected (k, t, 2) bool. outlier (k,) bool: some |w| > critical_value after any
    rejection (with 4 planes the bad plane cannot be identified, only flagged).
    chi2 (k,) = sum v^2 / sigma^2, dof (k,) = n_planes - 3, iterations (k,).
    sigma_dof (k, t, 2): dof of each plane's sigma (inf = exact, NaN = not seen).
    w_statistic (k, t, 2): the Student-t w before its normal-equivalent transform; w_dof
        (k, t, 2) its Welch-Satterthwaite dof. ``standardised`` is the normal-equivalent.
    coverage_dof (k,): effective dof of the point covariance; coverage_factor (k,): k of the
        ``coverage_probability`` region ``e^T C^-1 e <= k^2`` (3-D, F-based).
    outlier_rejection: whether planes were rejected (``remove_outliers``).
    """

    positions: np.ndarray
    covariance: np.ndarray
    covariance_noise: np.ndarray
    status: np.ndarray
    n_planes: np.ndarray
    geometry: np.ndarray
    condition: np.ndarray
    residuals: np.ndarray
    standardised: np.ndarray
    redundancy: np.ndarray
    sigma: np.ndarray
    weights: np.ndarray
    used: np.ndarray
    rejected: np.ndarray
    outlier: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    iterations: np.ndarray
    method: str
    weight_rule: str | None
    alpha: float
    critical_value: float
    includes_calibration_covariance: bool
    sigma_dof: np.ndarray | None = None
    w_statistic: np.ndarray | None = None
    w_dof: np.ndarray | None = None
    coverage_dof: np.ndarray | None = None
    coverage_factor: np.ndarray | None = None
    coverage_probability: float = 0.95
    outlier_rejection: bool = False
    notes: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> np.ndarray:
        return self.status == "ok"

    def coverage(self) -> dict[str, Any]:
        """The coverage convention of the point regions (result["coverage"])."""
        k1 = None
        if self.coverage_dof is not None:
            nu = self.coverage_dof
            k1 = np.full(nu.shape, float(stats.norm.isf((1 - self.coverage_probability) / 2)))
            fin = np.isfinite(nu) & (nu > 0)
            k1[fin] = stats.t.isf((1 - self.coverage_probability) / 2, nu[fin])
            k1[np.isnan(nu)] = np.nan
        return {"probability": self.coverage_probability, "dimension": 3,
                "method": "k^2 = 3 F(p; 3, dof), dof by Welch-Satterthwaite over the planes' "
                          "sigma dof (reference scans, distance term) and the calibration's; "
                          "covariance with the Kenward-Roger term for estimated weights; "
                          "k_axis = t(1 - (1 - p) / 2; dof) per coordinate; inf dof -> "
                          "chi-square / normal",
                "dof": jsonable(self.coverage_dof), "k": jsonable(self.coverage_factor),
                "k_axis": jsonable(k1)}

    def summary(self) -> dict[str, Any]:
        counts = {s: int(np.sum(self.status == s)) for s in STATUSES}
        return {"n_points": int(self.status.size), "status_counts": counts,
                "n_outlier_flagged": int(self.outlier.sum()),
                "n_planes_rejected": int(self.rejected.sum())}

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (NaN -> None); arrays as nested lists indexed like the input."""
        return {
            "method": self.method,
            "weight_rule": self.weight_rule,
            "alpha": self.alpha,
            "critical_value": self.critical_value,
            "includes_calibration_covariance": self.includes_calibration_covariance,
            "units": {"length": "mm", "angle": "rad"},
            "summary": self.summary(),
            "notes": list(self.notes),
            "positions": jsonable(self.positions),
            "covariance": jsonable(self.covariance),
            "covariance_noise": jsonable(self.covariance_noise),
            "status": self.status.tolist(),
            "n_planes": self.n_planes.tolist(),
            "geometry": jsonable(self.geometry),
            "condition": jsonable(self.condition),
            "residuals": jsonable(self.residuals),
            "standardised_residuals": jsonable(self.standardised),
            "redundancy": jsonable(self.redundancy),
            "sigma": jsonable(self.sigma),
            "weights": jsonable(self.weights),
            "rejected": self.rejected.tolist(),
            "outlier": self.outlier.tolist(),
            "chi2": jsonable(self.chi2),
            "dof": self.dof.tolist(),
            "iterations": self.iterations.tolist(),
            "sigma_dof": jsonable(self.sigma_dof),
            "w_statistic": jsonable(self.w_statistic),
            "w_dof": jsonable(self.w_dof),
            "outlier_rejection": self.outlier_rejection,
            "coverage": self.coverage(),
        }


# --------------------------------------------------------------------------------------------
def _resolve_transmitters(transmitters: Sequence[Transmitter] | WmpsCalibration
                          ) -> tuple[Sequence[Transmitter], np.ndarray | None]:
    if isinstance(transmitters, WmpsCalibration):
        return transmitters.transmitters, transmitters.covariance
    return list(transmitters), None


def _broadcast_sigma(sigma: Any, k: int, t: int, name: str = "sigma") -> np.ndarray:
    s = np.asarray(sigma, float)
    try:
        s = np.broadcast_to(s, (k, t, 2)) if s.ndim != 2 else np.broadcast_to(s[None], (k, t, 2))
    except ValueError as exc:
        raise DataError(f"{name} must be a scalar, (t, 2) = ({t}, 2) or (k, t, 2) = "
                        f"({k}, {t}, 2) array, got shape {np.shape(sigma)}", field=name) from exc
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise DataError(f"{name} must be finite and > 0 (rad)", field=name)
    return np.array(s)


def _sym_from(entries: dict[tuple[int, int], np.ndarray], k: int) -> np.ndarray:
    N = np.empty((k, 3, 3))
    for (a, b), val in entries.items():
        N[:, a, b] = val
        N[:, b, a] = val
    return N


def _gram(J: Sequence[np.ndarray], W: np.ndarray | None, k: int) -> np.ndarray:
    """sum_i W_i J_i^T J_i for Jacobian components J[a] (k, m); W (k, m) or None (= 1)."""
    JW = J if W is None else [j * W for j in J]
    return _sym_from({(a, b): np.einsum("ki,ki->k", JW[a], J[b])
                      for a in range(3) for b in range(a, 3)}, k)


def _mm3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Batched (k,3,3) @ (k,3,n) without per-matrix BLAS calls."""
    return A[:, :, 0, None] * B[:, None, 0] + A[:, :, 1, None] * B[:, None, 1] \
        + A[:, :, 2, None] * B[:, None, 2]


def _quad(A: np.ndarray, J: Sequence[np.ndarray]) -> np.ndarray:
    """Row-wise quadratic forms J_i A J_i^T, A (k,3,3) symmetric, J[a] (k, m) -> (k, m)."""
    out = A[:, 0, 0, None] * J[0] * J[0]
    out += A[:, 1, 1, None] * J[1] * J[1]
    out += A[:, 2, 2, None] * J[2] * J[2]
    out += 2.0 * A[:, 0, 1, None] * J[0] * J[1]
    out += 2.0 * A[:, 0, 2, None] * J[0] * J[2]
    out += 2.0 * A[:, 1, 2, None] * J[1] * J[2]
    return out


def _linear(P: np.ndarray, R: np.ndarray, T: np.ndarray, th: np.ndarray, used: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Paper eq. (2) per point; th, used (k, m). Returns (x (k,3), Frobenius condition (k,)).

    Row of plane (i, j): ``g^T R_i`` with ``g = R_z(theta)^T n``, right-hand side
    ``-g^T T_i - d``; ``g^T R_i = cos(theta) (a r0 + b r1) + sin(theta) (b r0 - a r1) + c r2``
    (r0, r1, r2 the rows of R_i), i.e. the affine maps of u, v, h.
    """
    k = th.shape[0]
    Au, Av, Ah, bu, bv, bh = affine_maps(P, R, T)
    ct, st = np.cos(th), np.sin(th)
    A = [np.where(used, ct * Au[n] + st * Av[n] + Ah[n], 0.0) for n in range(3)]
    rhs = np.where(used, -(ct * bu + st * bv + bh), 0.0)
    Ninv, _ = inv3_sym(_gram(A, None, k))
    Atb = np.stack([np.einsum("ki,ki->k", A[n], rhs) for n in range(3)], axis=1)
    x = np.einsum("kab,kb->ka", Ninv, Atb)
    nrm = np.sqrt(A[0] ** 2 + A[1] ** 2 + A[2] ** 2)
    inrm = np.divide(1.0, nrm, out=np.zeros_like(nrm), where=nrm > 0)
    return x, _frob_condition(_gram([An * inrm for An in A], None, k))


def _frob_condition(GtG: np.ndarray) -> np.ndarray:
    """sqrt(trace(M) trace(M^-1)) = ||G||_F ||G^+||_F >= cond_2(G) (at most sqrt(3) x)."""
    Ginv, det = inv3_sym(GtG)
    tr = np.einsum("kii->k", GtG)
    tri = np.einsum("kii->k", Ginv)
    with np.errstate(invalid="ignore"):
        cond = np.sqrt(tr * tri)
    return np.where((det > 0) & (tri > 0) & np.isfinite(cond), cond, np.inf)


def _residual_cost(ev: ModelEval, th: np.ndarray, W: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    r = np.where(W > 0, wrap_pi(th - ev.theta), 0.0)
    return r, np.einsum("ki,ki->k", W * r, r)


def _gn_step(ev: ModelEval, maps: tuple[np.ndarray, ...], r: np.ndarray, W: np.ndarray
             ) -> np.ndarray:
    k = r.shape[0]
    J = ev.jac_X_components(maps)
    N = _gram(J, W, k)
    Wr = W * r
    gr = np.stack([np.einsum("ki,ki->k", J[a], Wr) for a in range(3)], axis=1)
    Ninv, _ = inv3_sym(N)
    dx = np.einsum("kab,kb->ka", Ninv, gr)
    dx[~np.all(np.isfinite(dx), axis=1)] = np.nan
    return dx


def _empty_eval(k: int, m: int) -> ModelEval:
    f = np.full((k, m), np.nan)
    return ModelEval(theta=f.copy(), s=f.copy(), D=f.copy(), reach=np.zeros((k, m), bool),
                     u=f.copy(), v=f.copy(), h=f.copy(), rho=f.copy(), X=np.full((k, 3), np.nan))


def _gauss_newton(P: np.ndarray, R: np.ndarray, T: np.ndarray, th: np.ndarray,
                  W: np.ndarray, x0: np.ndarray, *, max_iter: int, tol: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, ModelEval]:
    """Batched GN with step halving; th, W (k, m).

    Returns (x, converged, iterations, model at the last evaluated iterate). A point is
    converged when its step is below ``tol`` (mm) -- that last tiny step is applied without a
    further model evaluation, so the returned model is that of the previous iterate, a
    first-order-negligible difference -- or when even 1/256 of the GN step no longer lowers
    its cost (numerical floor of the minimum).
    """
    k, m = th.shape
    x = x0.copy()
    conv = np.zeros(k, bool)
    iters = np.zeros(k, int)
    ev_out = _empty_eval(k, m)
    if k == 0:
        return x, conv, iters, ev_out
    maps = affine_maps(P, R, T)
    act = np.arange(k)
    th_a, W_a = th, W
    ev = evaluate(P, R, T, x, maps)
    r, cost = _residual_cost(ev, th_a, W_a)
    for _ in range(max_iter):
        dx = _gn_step(ev, maps, r, W_a)
        bad = np.isnan(dx[:, 0])
        dx[bad] = 0.0
        step = np.linalg.norm(dx, axis=1)
        iters[act] += 1
        small = (step < tol) & ~bad
        x[act[small]] += dx[small]
        conv[act[small]] = True
        stop = small | bad
        if stop.all() and act.size == k:  # everything stopped at once: no copies
            return x, conv, iters, ev
        if stop.any():
            ev_out.put(act[stop], ev.take(stop))
        big = np.flatnonzero(~stop)
        if big.size == 0:
            break
        dxb = dx[big]
        xn = x[act[big]] + dxb
        evn = evaluate(P, R, T, xn, maps)
        rn, costn = _residual_cost(evn, th_a[big], W_a[big])
        worse = costn > cost[big] * (1.0 + 1e-9) + 1e-300
        for _half in range(8):
            if not worse.any():
                break
            wi = np.flatnonzero(worse)
            dxb[wi] *= 0.5
            xn[wi] = x[act[big[wi]]] + dxb[wi]
            evw = evaluate(P, R, T, xn[wi], maps)
            rw, cw = _residual_cost(evw, th_a[big[wi]], W_a[big[wi]])
            evn.put(wi, evw)
            rn[wi], costn[wi] = rw, cw
            worse[wi] = cw > cost[big[wi]] * (1.0 + 1e-9) + 1e-300
        x[act[big[~worse]]] = xn[~worse]
        if worse.any():
            conv[act[big[worse]]] = True
            ev_out.put(act[big[worse]], ev.take(big[worse]))
        keep = ~worse
        if not keep.any():
            break
        sel = big[keep]
        act = act[sel]
        th_a, W_a = th_a[sel], W_a[sel]
        if keep.all():
            ev, r, cost = evn, rn, costn
        else:
            ev = evn.take(keep)
            r, cost = rn[keep], costn[keep]
    else:
        ev_out.put(act, ev)
    return x, conv, iters, ev_out


@dataclass
class _Stats:
    residuals: np.ndarray
    cov_noise: np.ndarray
    cov_cal: np.ndarray | None
    red: np.ndarray
    w: np.ndarray
    chi2: np.ndarray
    geometry: np.ndarray
    condition: np.ndarray
    reach_ok: np.ndarray
    finite: np.ndarray
    w_raw: np.ndarray
    w_dof: np.ndarray
    cov_dof: np.ndarray


def _satterthwaite(a: np.ndarray, nu: np.ndarray, axis: int = -1) -> np.ndarray:
    """Welch-Satterthwaite dof of ``sum a_j s_j^2`` with s_j^2 of dof nu_j (inf = exact)."""
    inv = np.where(np.isfinite(nu) & (nu > 0), 1.0 / np.where(nu > 0, nu, 1.0), 0.0)
    num = a.sum(axis=axis) ** 2
    den = (a**2 * inv).sum(axis=axis)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = num / den
    return np.where(den > 0, out, np.inf)


def _t_to_normal(w: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """Normal-equivalent of a Student-t statistic: same tail probability (inf dof: itself)."""
    fin = np.isfinite(w) & np.isfinite(nu)
    if not fin.any():
        return w
    out = w.copy()
    a = np.abs(w[fin])
    out[fin] = np.sign(w[fin]) * stats.norm.isf(stats.t.sf(a, nu[fin]))
    return out


def coverage_factors(dof: np.ndarray, p: float = 0.95, dim: int = 3) -> np.ndarray:
    """k with ``P(e^T C^-1 e <= k^2) = p``: ``k^2 = dim F(p; dim, dof)`` (chi-square at inf)."""
    nu = np.asarray(dof, float)
    k = np.full(nu.shape, np.sqrt(stats.chi2.ppf(p, dim)))
    fin = np.isfinite(nu) & (nu > 0)
    k[fin] = np.sqrt(dim * stats.f.ppf(p, dim, nu[fin]))
    k[np.isnan(nu)] = np.nan
    return k


def _statistics(P: np.ndarray, R: np.ndarray, T: np.ndarray, X: np.ndarray, th: np.ndarray,
                W: np.ndarray, noise: np.ndarray, used: np.ndarray, Cxi: np.ndarray | None,
                ev: ModelEval | None = None, nu: np.ndarray | None = None,
                estimated_weights: bool = False, nu_cal: float = np.inf) -> _Stats:
    """Covariances, redundancy numbers, standardised residuals at X (k,3); th etc. (k, m).

    ``ev`` is the model at (a negligible GN step from) X when the caller has it.
    ``nu`` (k, m): dof of each plane's noise sigma (inf = exact). ``estimated_weights``:
    the estimation weights are 1 / sigma^2 of those same estimated sigmas (then the
    Kenward-Roger term corrects the covariance, see :func:`position`). ``nu_cal``: dof of
    the calibration covariance.
    """
    k, m = th.shape
    t = m // 2
    maps = affine_maps(P, R, T)
    if ev is None:
        ev = evaluate(P, R, T, X, maps)
    r = np.where(used, wrap_pi(th - ev.theta), np.nan)
    J = [np.where(used, j, 0.0) for j in ev.jac_X_components(maps)]
    Wf = np.where(used, W, 0.0)
    var = np.where(used, noise**2, 0.0)
    Ninv, _ = inv3_sym(_gram(J, Wf, k))
    # v = (I - H) l with H = J N^-1 J^T W:  Var(v_i) = s_i^2 - 2 H_ii s_i^2 + J_i C J_i^T
    Hd = _quad(Ninv, J) * Wf
    if np.all(np.abs(Wf * var - used) <= 1e-9):  # W = Sigma^-1: C = N^-1, Var(v) = s^2 (1-h)
        cov = Ninv.copy()
        cv = var * (1.0 - Hd)
    else:  # sandwich for estimation weights that are not the inverse noise variances
        cov = _mm3(_mm3(Ninv, _gram(J, Wf * Wf * var, k)), Ninv)
        cv = var - 2.0 * Hd * var + _quad(cov, J)
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    pos = var > 0
    nu_m = np.full((k, m), np.inf) if nu is None else np.where(used, nu, np.inf)
    # per-plane contributions M_j = g_j g_j^T W_j^2 s_j^2 to the covariance, g_j = N^-1 J_j
    g = np.stack([Ninv[:, a, 0, None] * J[0] + Ninv[:, a, 1, None] * J[1]
                  + Ninv[:, a, 2, None] * J[2] for a in range(3)], axis=-1)  # (k, m, 3)
    cj = Wf * Wf * var  # (k, m)
    finite_nu = bool(np.any(np.isfinite(nu_m) & used))
    if finite_nu and estimated_weights:
        # Kenward-Roger for estimated weights w_j = 1 / s_j^2 (module docstring of
        # position): C = N^-1 + sum_j f_j M_j, f_j = 2 / (nu_j - 2) + 2 (1 - 2 h_j) /
        # (nu_j - 4), i.e. 4 r_j / nu_j to first order, with the moments of nu / chi^2_nu
        fin = np.isfinite(nu_m)
        n2 = np.where(fin, np.maximum(nu_m - 2.0, 0.5), np.inf)
        n4 = np.where(fin, np.maximum(nu_m - 4.0, 0.5), np.inf)
        fac = np.maximum(2.0 / n2 + 2.0 * (1.0 - 2.0 * Hd) / n4, -1.0)
        fac = np.where(used, fac, 0.0)
        cov = cov + np.einsum("km,kma,kmb->kab", fac * cj, g, g)
        cj_eff = cj * (1.0 + fac)
    else:
        cj_eff = cj
    with np.errstate(invalid="ignore", divide="ignore"):
        red = np.where(pos, np.clip(cv / np.where(pos, var, 1.0), 0.0, 1.0), np.nan)
        w = np.where(pos & (red > 1e-10), r / np.sqrt(np.maximum(cv, 1e-300)), np.nan)
        chi2 = np.where(pos, r**2 / np.where(pos, var, 1.0), 0.0).sum(axis=1)
    w_dof = np.full((k, m), np.inf)
    if finite_nu:
        # Var(v_i) = sum_j (I - H)_ij^2 s_j^2 (H = J N^-1 J^T W): Satterthwaite dof per plane
        for i in range(m):
            Pi = -np.einsum("ka,kma->km", g[:, i, :], np.stack(J, axis=-1)) * Wf
            Pi[:, i] += 1.0
            b = np.where(used, Pi**2 * var, 0.0)
            w_dof[:, i] = np.where(used[:, i], _satterthwaite(b, nu_m), np.inf)
    w_raw = w
    w = _t_to_normal(w, w_dof) if finite_nu else w
    # geometry: unit plane normals G = J * D / |n|
    scale = ev.D / np.linalg.norm(P[..., :3], axis=-1).reshape(1, m)
    GtG = _gram(J, scale * scale, k)
    Ginv, gdet = inv3_sym(GtG)
    tri = np.einsum("kii->k", Ginv)
    with np.errstate(invalid="ignore"):
        geometry = np.sqrt(tri)
        condition = np.sqrt(np.einsum("kii->k", GtG) * tri)
    condition = np.where((gdet > 0) & (tri > 0) & np.isfinite(condition), condition, np.inf)
    cov_cal = None
    if Cxi is not None:
        B = ev.jac_pose(P, R).reshape(k, t, 2, 6)
        JWB = np.stack([np.einsum("ktj,ktjp->ktp", (j * Wf).reshape(k, t, 2), B) for j in J],
                       axis=1)  # (k, 3, t, 6)
        # S = -N^-1 G with G = J^T W B (k, 3, 6t):  S C S^T = N^-1 (G C G^T) N^-1
        G = JWB.reshape(k, 3, 6 * t)
        # stacked (small) products: never wakes threaded BLAS workers, whose spinning costs
        # more than the product on a busy 2-core machine
        GC = np.matmul(G, Cxi)
        cov_cal = _mm3(_mm3(Ninv, np.einsum("kap,kbp->kab", GC, G)), Ninv)
        cov_cal = 0.5 * (cov_cal + np.swapaxes(cov_cal, 1, 2))
    reach_ok = np.all(ev.reach | ~used, axis=1)
    finite = np.all(np.isfinite(cov.reshape(k, 9)), axis=1) & np.all(np.isfinite(X), axis=1)
    # effective dof of the 3-D region: Welch-Satterthwaite of the variance along each
    # principal axis of C_total (planes' and calibration's shares, each with its dof),
    # combined as 3 / sum_a 1 / nu_a (a Wishart estimate with nu dof gives nu)
    Ctot = cov if cov_cal is None else cov + cov_cal
    cov_dof = np.full(k, np.inf)
    if finite_nu or (cov_cal is not None and np.isfinite(nu_cal)):
        ok_c = finite & np.all(np.isfinite(Ctot.reshape(k, 9)), axis=1)
        Cs = np.where(ok_c[:, None, None], Ctot, np.eye(3))
        lam_c, V = np.linalg.eigh(Cs)
        lam_c = np.maximum(lam_c, 1e-300)
        proj = np.einsum("kab,kma->kmb", V, g) ** 2 / lam_c[:, None, :]  # (k, m, 3)
        parts = [np.where(used[..., None], proj * cj_eff[..., None], 0.0)]
        nus = [np.broadcast_to(nu_m[..., None], proj.shape)]
        if cov_cal is not None:
            parts.append(np.einsum("kab,kbc,kca->ka", np.swapaxes(V, 1, 2), cov_cal,
                                   V)[:, None, :] / lam_c[:, None, :])
            nus.append(np.full((k, 1, 3), nu_cal))
        # the region's statistic is linear in the weights 1 / s_j^2, i.e. in inverse
        # chi-squares (relative variance 2 / (nu - 4)): Satterthwaite in nu - 4
        nu4 = np.maximum(np.concatenate(nus, axis=1) - 4.0, 0.5)
        nu_ax = _satterthwaite(np.concatenate(parts, axis=1), nu4, axis=1) + 4.0  # (k, 3)
        with np.errstate(divide="ignore"):
            cov_dof = 3.0 / np.sum(1.0 / nu_ax, axis=1)
    cov_dof = np.where(finite, cov_dof, np.nan)
    return _Stats(residuals=r, cov_noise=cov, cov_cal=cov_cal, red=red, w=w, chi2=chi2,
                  geometry=geometry, condition=condition, reach_ok=reach_ok, finite=finite,
                  w_raw=w_raw, w_dof=w_dof, cov_dof=cov_dof)


# --------------------------------------------------------------------------------------------
def position(transmitters: Sequence[Transmitter] | WmpsCalibration, theta: np.ndarray, *,
             method: Method = "angle", sigma: Any = None,
             references: ReferenceField | None = None, weight_rule: WeightRule = "nearest",
             idw_power: float = 2.0, calibration_covariance: bool = True,
             alpha: float = 0.001, remove_outliers: bool = False, max_rejections: int = 1,
             min_planes: int = 4, max_condition: float = 1e4, max_iter: int = 20,
             tol: float = 1e-5, chunk_size: int = 4096, sigma_dof: Any = None,
             weight_uncertainty: bool = True, sigma_growth_per_m: float = 0.0,
             coverage_probability: float = 0.95) -> PositionResult:
    """Position k receivers from their scan angles.

    transmitters: the network (poses global -> transmitter) or a :class:`WmpsCalibration`
        (then its pose covariance is propagated unless ``calibration_covariance=False``).
    theta: (k, t, 2) scan angles in rad (any real value, wrapped internally); NaN = not seen.
    method: see module docstring. sigma: angle noise (rad), scalar / (t, 2) / (k, t, 2):
        the weights of "angle-fixed", and the noise model of "linear"/"angle" covariances. If
        neither sigma nor references is given, "linear"/"angle" use a pooled a-posteriori
        sigma from all points' residuals (stated in ``notes``).
    references: reference-receiver noise field; required for "angle-dynamic" (weights), and
        the noise model of "linear"/"angle" when sigma is None.
    alpha: level of the per-plane w-test (Baarda); remove_outliers: reject the plane with the
        largest |w| and re-solve (up to ``max_rejections`` times per point, only where the
        bad plane is identifiable, i.e. >= min_planes + 1 planes).
    min_planes: fewer used planes -> "too_few_planes" (4 = two transmitters).
    max_condition: condition number of the unit-normal matrix above which a point is
        "parallel_planes". tol: GN step tolerance (mm); the converging step is applied, so
        the remaining error is of the order of the next GN step (~tol^2 / position error,
        typically < 1e-9 mm), far below any wMPS uncertainty.
    chunk_size: points per vectorised block (memory/cache tuning only; results do not
        depend on it).
    sigma_dof: degrees of freedom of ``sigma`` (scalar / (t, 2) / (k, t, 2); default inf =
        exact). With references, the dof come from their scans
        (:meth:`ReferenceField.dof_at`, with ``sigma_growth_per_m``); a pooled a-posteriori
        sigma has the pooled dof. ``weight_uncertainty=False`` treats every sigma as exact
        (the pre-issue-10 behaviour, kept for comparison).
    coverage_probability: p of the per-point region ``e^T C^-1 e <= k^2`` (result fields
        ``coverage_dof``, ``coverage_factor``).

    Estimated sigmas (dof nu_j < inf) change three things:

    * the w-test: ``w_i = v_i / sqrt(sum_j (I-H)_ij^2 s_j^2)`` is Student-t with the
      Welch-Satterthwaite dof of that sum (``w_dof``); ``standardised`` holds its
      normal-equivalent (same tail probability), so ``|w| > critical_value`` is the t-test at
      ``alpha`` and every consumer keeps one critical value;
    * the covariance, when the weights are ``1 / s^2`` of those sigmas (Kenward-Roger):
      ``N^-1`` from estimated weights is biased low by ``sum_j (2 r_j / nu_j) M_j`` (M_j
      plane j's contribution, r_j = 1 - h_j its redundancy) and the estimate's real
      covariance is as much above ``N^-1`` of the true weights, so
      ``C = N^-1 + sum_j f_j M_j`` with ``f_j = 2 / (nu_j - 2) + 2 (1 - 2 h_j) / (nu_j - 4)``
      (= 4 r_j / nu_j to first order; the exact mean 1 / (nu - 2) and variance
      2 / (nu - 4) of the relative weight error of ``nu / chi^2_nu``). Needs nu_j > 4
      (S >= 6 scans); below, the denominators are clipped and the region under-covers;
    * the coverage factor: ``k^2 = 3 F(p; 3, nu_eff)``: along each principal axis a of C
      the planes' (and the calibration covariance's) shares ``a_j`` of the variance give
      ``nu_a - 4 = (sum a_j)^2 / sum a_j^2 / (nu_j - 4)`` (Welch-Satterthwaite on the inverse
      chi-squares the region is linear in: it returns nu for one plane), and
      ``nu_eff = 3 / sum_a 1 / nu_a``.
    """
    if method not in METHODS:
        raise DataError(f"unknown method {method!r}; use one of {', '.join(METHODS)}",
                        field="method")
    trs, Cxi = _resolve_transmitters(transmitters)
    if not calibration_covariance:
        Cxi = None
    P, R, T = stack_transmitters(trs)
    t = P.shape[0]
    th_in = np.asarray(theta, float)
    if th_in.ndim == 2 and th_in.shape[1] == 2 * t:
        th_in = th_in.reshape(-1, t, 2)
    if th_in.ndim != 3 or th_in.shape[1:] != (t, 2):
        raise DataError(f"theta must have shape (k, {t}, 2) for {t} transmitters, got "
                        f"{th_in.shape}", field="theta")
    if np.any(np.isinf(th_in)):
        raise DataError("theta contains infinite values (use NaN for a plane not seen)",
                        field="theta")
    if min_planes < 3:
        raise DataError("min_planes must be >= 3 (three unknowns per point)", field="min_planes")
    k = th_in.shape[0]
    m = 2 * t
    used = np.isfinite(th_in).reshape(k, m)
    th = np.where(used, wrap_2pi(np.nan_to_num(th_in)).reshape(k, m), 0.0)
    notes: list[str] = []

    if references is not None and references.n_transmitters != t:
        raise DataError(f"references have {references.n_transmitters} transmitters, the "
                        f"network has {t}", field="references")
    if method == "angle-dynamic":
        if references is None:
            raise DataError("method 'angle-dynamic' needs reference receivers (references=)",
                            field="references")
        if sigma is not None:
            raise DataError("method 'angle-dynamic' takes its sigma from the references; do "
                            "not pass sigma", field="sigma")
    if method == "angle-fixed" and sigma is None:
        raise DataError("method 'angle-fixed' needs per-plane sigma (rad)", field="sigma")
    if not 0.0 < coverage_probability < 1.0:
        raise DataError("coverage_probability must be in (0, 1)", field="coverage_probability")

    n_planes = used.sum(axis=1)
    status = np.full(k, "ok", dtype="<U16")
    status[n_planes < min_planes] = "too_few_planes"
    x_lin = np.full((k, 3), np.nan)
    cond = np.full(k, np.inf)
    # points are processed in chunks: small arrays stay in cache and allocator churn stays low
    chunks = [np.arange(i, min(i + chunk_size, k)) for i in range(0, k, max(chunk_size, 1))]
    for c in chunks:
        cc = c[n_planes[c] >= 3]
        if cc.size:
            x_lin[cc], cond[cc] = _linear(P, R, T, th[cc], used[cc])
    status[(status == "ok") & ~(cond <= max_condition)] = "parallel_planes"
    status[(status == "ok") & ~np.all(np.isfinite(x_lin), axis=1)] = "parallel_planes"

    # --- noise model and estimation weights ------------------------------------------------
    noise: np.ndarray | None = None
    nu = np.full((k, m), np.inf)
    if sigma is not None:
        noise = _broadcast_sigma(sigma, k, t).reshape(k, m)
        if sigma_dof is not None:
            nu = np.array(np.broadcast_to(np.asarray(sigma_dof, float) if np.ndim(sigma_dof)
                                          != 2 else np.asarray(sigma_dof, float)[None],
                                          (k, t, 2))).reshape(k, m)
            if np.any(np.isnan(nu)) or np.any(nu <= 0):
                raise DataError("sigma_dof must be > 0 (inf = exact)", field="sigma_dof")
    elif references is not None:
        Xq = np.where(np.isfinite(x_lin), x_lin, 0.0)
        nz, nn = references.sigma_at(Xq, weight_rule, power=idw_power)
        noise = nz.reshape(k, m)
        notes += nn
        nu = references.dof_at(Xq, weight_rule, power=idw_power,
                               growth_per_m=sigma_growth_per_m).reshape(k, m)
    if method in ("angle-fixed", "angle-dynamic"):
        assert noise is not None
        W_est = 1.0 / noise**2
        if method == "angle-dynamic":
            notes.append(f"dynamic weights by rule '{weight_rule}' looked up at the linear "
                         f"solution")
    else:
        W_est = np.ones((k, m))
    rejected = np.zeros((k, m), bool)
    X = np.full((k, 3), np.nan)
    iters = np.zeros(k, int)
    W_used = np.zeros((k, m))
    crit = baarda_critical(alpha)
    Cn = np.full((k, 3, 3), np.nan)
    Ct = np.full((k, 3, 3), np.nan)
    resid = np.full((k, m), np.nan)
    red = np.full((k, m), np.nan)
    wstd = np.full((k, m), np.nan)
    chi2 = np.full(k, np.nan)
    geom = np.full(k, np.nan)
    w_raw = np.full((k, m), np.nan)
    w_dof = np.full((k, m), np.inf)
    cov_dof = np.full(k, np.nan)
    use_now = used.copy()
    est_w = method in ("angle-fixed", "angle-dynamic")
    nu_cal = np.inf
    if isinstance(transmitters, WmpsCalibration) and Cxi is not None:
        if transmitters.meta.get("covariance_scaled_by_variance_factor") and \
                transmitters.dof > 0:
            nu_cal = float(transmitters.dof)
        elif transmitters.meta.get("covariance_dof") is not None:
            nu_cal = float(transmitters.meta["covariance_dof"])

    def estimate(idx: np.ndarray, use: np.ndarray, xs: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, ModelEval]:
        if method == "linear":
            xl, _ = _linear(P, R, T, th[idx], use)
            xl_ok = np.all(np.isfinite(xl), axis=1)
            ev = evaluate(P, R, T, np.where(xl_ok[:, None], xl, 0.0))
            Wl = np.where(use, ev.D**2, 0.0)
            return xl, xl_ok, np.zeros(idx.size, int), Wl, ev
        We = np.where(use, W_est[idx], 0.0)
        xg, cv, it, ev = _gauss_newton(P, R, T, th[idx], We, xs, max_iter=max_iter, tol=tol)
        return xg, cv, it, We, ev

    def solve_chunk(c: np.ndarray) -> ModelEval | None:
        act = c[status[c] == "ok"]
        if act.size == 0:
            return None
        xa, conv, it, Wa, ev_a = estimate(act, used[act], x_lin[act])
        X[act], iters[act], W_used[act] = xa, it, Wa
        status[act[~conv]] = "no_convergence"
        return ev_a.take(conv) if not conv.all() else ev_a

    def stats_into(idx: np.ndarray, noise_f: np.ndarray, ev: ModelEval | None = None) -> None:
        st = _statistics(P, R, T, X[idx], th[idx], W_used[idx], noise_f[idx], use_now[idx],
                         Cxi, ev, nu=nu[idx] if weight_uncertainty else None,
                         estimated_weights=est_w, nu_cal=nu_cal)
        resid[idx], red[idx], wstd[idx] = st.residuals, st.red, st.w
        w_raw[idx], w_dof[idx], cov_dof[idx] = st.w_raw, st.w_dof, st.cov_dof
        chi2[idx], geom[idx], Cn[idx] = st.chi2, st.geometry, st.cov_noise
        cond[idx] = st.condition
        Ct[idx] = st.cov_noise if st.cov_cal is None else st.cov_noise + st.cov_cal
        status[idx[~(st.reach_ok & st.finite)]] = "no_convergence"

    def finish_chunk(c: np.ndarray, noise_f: np.ndarray, ev: ModelEval | None) -> None:
        okc = c[status[c] == "ok"]
        if okc.size == 0:
            return
        stats_into(okc, noise_f, ev)
        for _ in range(max_rejections if remove_outliers else 0):
            okidx = c[status[c] == "ok"]
            aw = np.abs(np.nan_to_num(wstd[okidx], nan=0.0))
            n_now = use_now[okidx].sum(axis=1)
            cand_r = (aw.max(axis=1, initial=0.0) > crit) & (n_now >= min_planes + 1)
            if not cand_r.any():
                break
            ridx = okidx[cand_r]
            worst = np.argmax(aw[cand_r], axis=1)
            use_now[ridx, worst] = False
            rejected[ridx, worst] = True
            xr, cvr, itr, Wr, evr = estimate(ridx, use_now[ridx], X[ridx])
            X[ridx], iters[ridx] = xr, iters[ridx] + itr
            W_used[ridx] = Wr
            status[ridx[~cvr]] = "no_convergence"
            resid[ridx], red[ridx], wstd[ridx] = np.nan, np.nan, np.nan
            w_raw[ridx], w_dof[ridx], cov_dof[ridx] = np.nan, np.inf, np.nan
            stats_into(ridx[cvr], noise_f, evr.take(cvr))

    if noise is not None:
        for c in chunks:
            finish_chunk(c, noise, solve_chunk(c))
    else:  # pooled a-posteriori noise from unit-weight angle residuals (two passes)
        for c in chunks:
            solve_chunk(c)
        okp = np.flatnonzero(status == "ok")
        s_pool = np.nan
        dof_tot = 0
        if okp.size:
            ss = 0.0
            for c in chunks:
                cc = c[status[c] == "ok"]
                if cc.size:
                    evp = evaluate(P, R, T, X[cc])
                    ss += float(np.sum(np.where(used[cc], wrap_pi(th[cc] - evp.theta), 0.0) ** 2))
            dof_tot = int(np.sum(n_planes[okp] - 3))
            if dof_tot > 0:
                s_pool = float(np.sqrt(ss / dof_tot))
        if not (np.isfinite(s_pool) and s_pool > 0):
            s_pool = np.nan
            notes.append("no noise model: neither sigma nor references given and no "
                         "redundancy to pool; covariances are NaN")
        else:
            notes.append(f"no noise model given: pooled a-posteriori angle sigma "
                         f"{s_pool:.3e} rad from {okp.size} points")
        noise = np.full((k, m), s_pool)
        if np.isfinite(s_pool):
            nu = np.full((k, m), float(dof_tot))
        for c in chunks:
            finish_chunk(c, noise, None)
    noise_out: np.ndarray = noise

    n_used = use_now.sum(axis=1)
    okf = status == "ok"
    aw = np.abs(np.nan_to_num(wstd, nan=0.0))
    outlier = okf & (aw.max(axis=1, initial=0.0) > crit)

    # failed points: no position, no covariance (never a silent wrong point)
    bad = ~okf
    X[bad] = np.nan
    Cn[bad] = np.nan
    Ct[bad] = np.nan
    geom[bad] = np.nan
    cov_dof[bad] = np.nan
    if not weight_uncertainty:
        nu = np.full((k, m), np.inf)
        notes.append("weight_uncertainty off: sigmas treated as exact")

    def sh(a: np.ndarray) -> np.ndarray:
        return a.reshape(k, t, 2)

    return PositionResult(
        positions=X, covariance=Ct, covariance_noise=Cn, status=status, n_planes=n_used,
        geometry=geom, condition=cond, residuals=sh(resid), standardised=sh(wstd),
        redundancy=sh(red), sigma=sh(noise_out), weights=sh(np.where(use_now, W_used, 0.0)),
        used=sh(use_now), rejected=sh(rejected), outlier=outlier,
        chi2=np.where(okf, chi2, np.nan), dof=np.maximum(n_used - 3, 0), iterations=iters,
        sigma_dof=sh(np.where(used, nu, np.nan)), w_statistic=sh(w_raw),
        w_dof=sh(np.where(np.isfinite(w_raw), w_dof, np.nan)), coverage_dof=cov_dof,
        coverage_factor=coverage_factors(cov_dof, coverage_probability),
        coverage_probability=float(coverage_probability),
        outlier_rejection=bool(remove_outliers),
        method=method,
        weight_rule=weight_rule if (method == "angle-dynamic" or (sigma is None and references
                                                                  is not None)) else None,
        alpha=float(alpha), critical_value=crit,
        includes_calibration_covariance=Cxi is not None, notes=tuple(notes))
