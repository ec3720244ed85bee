"""Gauss-Newton / Levenberg-Marquardt with Schur-complement elimination of point blocks.

Generic machinery for bundle-type least-squares problems whose unknowns split into

* ``theta`` (p,): a few *system* parameters shared by every observation (station
  coordinates, transmitter orientations, a home point, ...), and
* ``points`` (m, b): one small block of ``b`` unknowns per point (``b = 3`` for
  target / receiver coordinates), each observation depending on exactly one point.

Observations are arranged as a dense ``(m, K)`` table: row ``j`` holds the ``K``
observation slots of point ``j`` (e.g. one per station, or per station and kind);
a slot that is missing or rejected has weight 0.  A model function returns, at the
current estimate,

* ``r``  (..., m, K)    residuals v = observed - computed (0 where weight 0),
* ``Jt`` (..., m, K, b) derivatives of *computed* w.r.t. the slot's own point block,
* ``Js`` (..., m, K, p) derivatives of *computed* w.r.t. the system parameters.

Weights ``w`` (..., m, K) are 1/sigma^2.  The normal matrix

    N = [[N_ss, N_st], [N_ts, N_tt]],   N_tt = blockdiag(C_1, ..., C_m),  C_j (b, b)

is reduced to ``N_red = N_ss - sum_j N_sj C_j^-1 N_js`` (p, p), so the work per
iteration and the memory are linear in m; no Python loop runs over points.

Every function accepts an optional leading batch shape ``...`` (e.g. Monte Carlo
trials, or several start values solved at once); the batch members are independent
problems sharing the array layout (and optionally the weights).

Units: whatever the caller uses (mm in this project); the solver is unit-agnostic
except for the step tolerance, which is relative to the size of the unknowns.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

ModelFunction = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]

#: integer status -> termination reason (scipy-style table)
TERMINATION = {
    -1: "singular normal matrix",
    0: "maximum number of iterations reached",
    1: "step tolerance reached",
    2: "cost reduction below tolerance",
}


# --------------------------------------------------------------------------- small linear algebra
def _sym3_cofactors(M: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """The six distinct cofactors (00, 01, 02, 11, 12, 22) and the determinant of
    symmetric 3x3 matrices, batched over leading axes (only the upper triangle is read)."""
    a, b, c = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
    d, e, f = M[..., 1, 1], M[..., 1, 2], M[..., 2, 2]
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    D = a * f - c * c
    E = b * c - a * e
    F = a * d - b * b
    det = a * A + b * B + c * C
    return (A, B, C, D, E, F), det


def _sym3_from_cofactors(cof: tuple[np.ndarray, ...], inv_det: np.ndarray,
                         shape: tuple[int, ...]) -> np.ndarray:
    """Symmetric (..., 3, 3) matrices ``cofactors * inv_det``."""
    A, B, C, D, E, F = cof
    out = np.empty(shape, dtype=float)
    out[..., 0, 0] = A * inv_det
    out[..., 0, 1] = out[..., 1, 0] = B * inv_det
    out[..., 0, 2] = out[..., 2, 0] = C * inv_det
    out[..., 1, 1] = D * inv_det
    out[..., 1, 2] = out[..., 2, 1] = E * inv_det
    out[..., 2, 2] = F * inv_det
    return out


def inv_sym3(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of symmetric 3x3 matrices by cofactors, batched over leading axes.

    Returns ``(inverse, determinant)``; singular blocks (det <= 0 relative to the
    scale) give an inverse of NaN so that the caller can detect them.
    """
    cof, det = _sym3_cofactors(M)
    a, d, f = M[..., 0, 0], M[..., 1, 1], M[..., 2, 2]
    scale = (a * d * f) + 1e-300
    bad = ~(det > 1e-14 * np.abs(scale))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = np.where(bad, np.nan, 1.0 / np.where(bad, 1.0, det))
    return _sym3_from_cofactors(cof, inv_det, M.shape), det


def inv_sym3_unguarded(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`inv_sym3` without the singularity guard: the cofactors times ``1 / det``.

    Identical to :func:`inv_sym3` for regular matrices; singular ones give inf/NaN entries
    (and a tiny det a huge but finite inverse), so callers check ``det`` or a condition
    number themselves.  Returns ``(inverse, determinant)``.
    """
    cof, det = _sym3_cofactors(M)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / det
    return _sym3_from_cofactors(cof, inv_det, M.shape), det


def inv_blocks(C: np.ndarray) -> np.ndarray:
    """Inverse of symmetric positive (semi)definite b x b blocks, batched (NaN if singular)."""
    b = C.shape[-1]
    if b == 3:
        return inv_sym3(C)[0]
    if b == 1:
        with np.errstate(divide="ignore"):
            return np.where(C > 0, 1.0 / np.where(C > 0, C, 1.0), np.nan)
    out = np.full(C.shape, np.nan)
    ok = np.linalg.cond(C) < 1e14
    out[ok] = np.linalg.inv(C[ok])
    return out


def solve_spd(N: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``N x = rhs`` for batched symmetric positive definite N (..., p, p).

    Jacobi-scaled (so parameters of different units are balanced) and LU-solved (one
    LAPACK call for the whole batch); if that fails, members whose matrix is not positive
    definite fall back to a pseudo-inverse.
    Returns ``(x, ok)``, ``ok`` False where the fallback was needed.
    """
    d = np.sqrt(np.clip(np.diagonal(N, axis1=-2, axis2=-1), 1e-300, None))
    Ns = N / d[..., :, None] / d[..., None, :]
    rs = rhs / d
    ok = np.ones(N.shape[:-2], dtype=bool)
    try:
        x = np.linalg.solve(Ns, rs[..., None])[..., 0]
        if not np.all(np.isfinite(x)):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        flat = Ns.reshape(-1, *Ns.shape[-2:])
        rf = rs.reshape(-1, rs.shape[-1])
        xs = np.empty_like(rf)
        okf = ok.reshape(-1)
        for i in range(flat.shape[0]):  # rare failure path only
            try:
                Li = np.linalg.cholesky(flat[i])
                xs[i] = np.linalg.solve(Li.T, np.linalg.solve(Li, rf[i]))
            except np.linalg.LinAlgError:
                xs[i] = np.linalg.pinv(flat[i]) @ rf[i]
                okf[i] = False
        x = xs.reshape(rs.shape)
        ok = okf.reshape(ok.shape)
    return x / d, ok


def constrained_inverse(N: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Generalised inverse of a rank-deficient normal matrix under constraints G^T x = 0.

    ``N`` (p, p) has a datum defect c; ``G`` (p, c) spans the constraints (inner
    constraints: the null-space directions restricted to the parameters that define
    the datum). Returns the top-left block of ``[[N, G], [G^T, 0]]^-1``; with G the
    full null space this is the pseudo-inverse (minimum trace), with G restricted to
    a subset it is the minimum-trace inverse for that subset (partial inner constraints).
    """
    p, c = G.shape
    d = np.sqrt(np.clip(np.diag(N), 1e-300, None))
    Gs = G / np.linalg.norm(G, axis=0)
    Ns = N / d[:, None] / d[None, :]
    Gs = Gs / d[:, None]
    Gs = Gs / np.linalg.norm(Gs, axis=0)
    M = np.zeros((p + c, p + c))
    M[:p, :p] = Ns
    M[:p, p:] = Gs
    M[p:, :p] = Gs.T
    Minv = np.linalg.inv(M)
    Q = Minv[:p, :p] / d[:, None] / d[None, :]
    return 0.5 * (Q + Q.T)


# --------------------------------------------------------------------------- normal equations
@dataclass(frozen=True)
class NormalBlocks:
    """Blocks of the normal equations (shapes with optional leading batch ``...``).

    C (..., m, b, b), Nts (..., m, b, p), Nss (..., p, p), bt (..., m, b), bs (..., p).
    """

    C: np.ndarray
    Nts: np.ndarray
    Nss: np.ndarray
    bt: np.ndarray
    bs: np.ndarray


def normal_blocks(r: np.ndarray, w: np.ndarray, Jt: np.ndarray, Js: np.ndarray, *,
                  sqrt_w: np.ndarray | None = None) -> NormalBlocks:
    """Assemble the normal-equation blocks from residuals, weights and Jacobians.

    ``r`` (..., m, K), ``w`` (..., m, K) (broadcastable), ``Jt`` (..., m, K, b),
    ``Js`` (..., m, K, p); ``sqrt_w`` optionally the precomputed sqrt(w). Cost
    O(m K (b + p)^2).
    """
    sw = np.sqrt(w) if sqrt_w is None else sqrt_w
    At = Jt * sw[..., None]
    As = Js * sw[..., None]
    rw = r * sw
    AtT = np.swapaxes(At, -1, -2)
    C = AtT @ At
    Nts = AtT @ As
    bt = (AtT @ rw[..., None])[..., 0]
    p = Js.shape[-1]
    Asf = As.reshape(*As.shape[:-3], -1, p)
    Nss = np.swapaxes(Asf, -1, -2) @ Asf
    bs = (np.swapaxes(Asf, -1, -2) @ rw.reshape(*rw.shape[:-2], -1)[..., None])[..., 0]
    return NormalBlocks(C, Nts, Nss, bt, bs)


def reduce_normal(blocks: NormalBlocks, damping: np.ndarray | float = 0.0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Schur complement of the point blocks, with optional Marquardt damping.

    ``damping`` lambda (scalar or batch-shaped) adds ``lambda * diag(N)`` to every
    diagonal. Returns ``(Nred (..., p, p), bred (..., p), Cinv (..., m, b, b),
    E = Cinv Nts (..., m, b, p), Cinv_bt (..., m, b))``.
    """
    C, Nts, Nss, bt, bs = blocks.C, blocks.Nts, blocks.Nss, blocks.bt, blocks.bs
    lam = np.asarray(damping, float)
    if np.any(lam != 0):
        ib = np.arange(C.shape[-1])
        ip = np.arange(Nss.shape[-1])
        C = C.copy()
        Nss = Nss.copy()
        C[..., ib, ib] *= 1.0 + lam[..., None, None]
        Nss[..., ip, ip] *= 1.0 + lam[..., None]
    Cinv = inv_blocks(C)
    E = Cinv @ Nts
    Cb = (Cinv @ bt[..., None])[..., 0]
    m, b, p = Nts.shape[-3:]
    NtsT = np.swapaxes(Nts.reshape(*Nts.shape[:-3], m * b, p), -1, -2)
    Nred = Nss - NtsT @ E.reshape(*E.shape[:-3], m * b, p)
    Nred = 0.5 * (Nred + np.swapaxes(Nred, -1, -2))
    bred = bs - (NtsT @ Cb.reshape(*Cb.shape[:-2], m * b)[..., None])[..., 0]
    return Nred, bred, Cinv, E, Cb


def schur_step(blocks: NormalBlocks, damping: np.ndarray | float = 0.0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One (damped) Gauss-Newton step: returns ``(dtheta (..., p), dpoints (..., m, b), ok)``."""
    Nred, bred, _Cinv, E, Cb = reduce_normal(blocks, damping)
    dth, ok = solve_spd(Nred, bred)
    dP = Cb - (E @ dth[..., None, :, None])[..., 0]
    ok = ok & np.all(np.isfinite(dP), axis=(-2, -1))
    return dth, dP, ok


# --------------------------------------------------------------------------- LM driver
@dataclass
class SchurLMResult:
    """Outcome of :func:`schur_lm` (arrays carry the batch shape of the start values).

    ``cost`` is v^T W v (dimensionless with w = 1/sigma^2); ``history`` holds
    (iteration, cost, step_norm) with cost summed and step_norm maximised over the batch.
    """

    theta: np.ndarray
    points: np.ndarray
    r: np.ndarray
    Jt: np.ndarray
    Js: np.ndarray
    cost: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    history: list[tuple[int, float, float]] = field(default_factory=list)

    @property
    def converged(self) -> np.ndarray:
        return self.status > 0


def schur_lm(fun: ModelFunction, theta0: np.ndarray, points0: np.ndarray, w: np.ndarray, *,
             max_iterations: int = 100, xtol: float = 1e-10, ftol: float = 1e-12,
             damping: float = 1e-8, levenberg_marquardt: bool = True) -> SchurLMResult:
    """Minimise sum w r^2 over (theta, points) by Schur-complement Gauss-Newton / LM.

    Parameters
    ----------
    fun : callable ``fun(theta (..., p), points (..., m, b)) -> (r, Jt, Js)``
        residuals observed - computed and the Jacobians of *computed* (module docstring).
    theta0, points0 : start values, (..., p) and (..., m, b).
    w : (..., m, K) weights 1/sigma^2 (0 = unused slot), broadcast against the batch.
    xtol : convergence when max|step| <= xtol * (xtol + max|unknowns|) (per batch member).
    ftol : convergence when the accepted (or the predicted) cost reduction <= ftol * cost;
        the prediction ``delta^T J^T W r`` stops the iteration once further progress would
        be at round-off level (cost evaluation noise is ~1e-12 relative).
    damping : initial Marquardt lambda (relative to diag N); 0 with
        ``levenberg_marquardt=False`` gives pure Gauss-Newton.

    Batch members iterate independently (own lambda, own termination); members that
    have terminated are frozen.  With a 1-D batch and a model offering
    ``fun.subset(index) -> model`` for a subset of the batch, the last few unconverged
    members (<= 25 %) are finished on their own so the rest are not recomputed.
    Status codes: see :data:`TERMINATION`.
    """
    theta = np.array(theta0, dtype=float)
    points = np.array(points0, dtype=float)
    batch = theta.shape[:-1]
    r, Jt, Js = fun(theta, points)
    cost = np.sum(w * r * r, axis=(-2, -1))
    lam = np.full(batch, damping if levenberg_marquardt else 0.0)
    status = np.zeros(batch, dtype=int)
    iters = np.zeros(batch, dtype=int)
    history: list[tuple[int, float, float]] = [(0, float(np.sum(cost)), float("nan"))]
    sw = np.sqrt(w)
    single = batch == ()
    for it in range(1, max_iterations + 1):
        active = status == 0
        blocks = normal_blocks(r, w, Jt, Js, sqrt_w=sw)
        dth, dP, ok = schur_step(blocks, lam)
        dth = np.where(ok[..., None], dth, 0.0)
        dP = np.where(ok[..., None, None], dP, 0.0)
        # reduction of the cost predicted by the linear model (~ delta^T J^T W r)
        predicted = np.sum(dth * blocks.bs, axis=-1) + np.sum(dP * blocks.bt, axis=(-2, -1))
        th_new = theta + dth
        P_new = points + dP
        r2, Jt2, Js2 = fun(th_new, P_new)
        cost2 = np.sum(w * r2 * r2, axis=(-2, -1))
        finite = np.isfinite(cost2)
        if levenberg_marquardt:
            accept = active & ok & finite & (cost2 <= cost)
        else:
            accept = active & ok & finite
        step = np.maximum(np.max(np.abs(dth), axis=-1), np.max(np.abs(dP), axis=(-2, -1)))
        size = np.maximum(np.max(np.abs(theta), axis=-1), np.max(np.abs(points), axis=(-2, -1)))
        reduction = cost - cost2
        iters = np.where(active, it, iters)
        conv_x = accept & (step <= xtol * (xtol + size))
        conv_f = accept & ~conv_x & ((reduction <= ftol * cost) | (predicted <= ftol * cost))
        # a rejected step that is tiny, or that changes the cost only at round-off level,
        # also means we are at the minimum
        stuck = active & ok & ~accept & ((step <= xtol * (xtol + size)) | (
            finite & (np.abs(reduction) <= 1e-12 * np.abs(cost))) | (
            predicted <= ftol * cost))
        singular = active & ~ok & (lam > 1e6 if levenberg_marquardt else True)
        if single:
            if accept:
                theta, points, r, Jt, Js, cost = th_new, P_new, r2, Jt2, Js2, cost2
        else:
            a3 = accept[..., None]
            theta = np.where(a3, th_new, theta)
            points = np.where(a3[..., None], P_new, points)
            r = np.where(a3[..., None], r2, r)
            Jt = np.where(a3[..., None, None], Jt2, Jt)
            Js = np.where(a3[..., None, None], Js2, Js)
            cost = np.where(accept, cost2, cost)
        if levenberg_marquardt:
            lam = np.where(accept, np.maximum(lam * 0.1, 1e-15), lam * 10.0)
        status = np.where(active & (conv_x | stuck), 1, status)
        status = np.where(active & conv_f, 2, status)
        status = np.where(active & singular & (status == 0), -1, status)
        status = np.where(active & levenberg_marquardt & (lam > 1e12) & (status == 0), 2, status)
        history.append((it, float(np.sum(cost)), float(np.max(np.where(active, step, 0.0)))))
        if not np.any(status == 0):
            break
        # stragglers: finish the few unconverged batch members on their own (needs a
        # model with ``subset(index)``), so the converged majority is not recomputed
        still = np.flatnonzero(status == 0) if len(batch) == 1 else None
        if (still is not None and hasattr(fun, "subset") and it < max_iterations
                and still.size <= 0.25 * batch[0]):
            wb = w[still] if (np.ndim(w) == r.ndim and w.shape[0] == batch[0]) else w
            sub = schur_lm(fun.subset(still), theta[still], points[still], wb,
                           max_iterations=max_iterations - it, xtol=xtol, ftol=ftol,
                           damping=damping, levenberg_marquardt=levenberg_marquardt)
            theta[still], points[still] = sub.theta, sub.points
            r[still], Jt[still], Js[still] = sub.r, sub.Jt, sub.Js
            cost[still], status[still] = sub.cost, sub.status
            iters[still] = it + sub.iterations
            history.extend((it + i, float(np.sum(cost)), s_) for i, _c, s_ in sub.history[1:])
            break
    return SchurLMResult(theta, points, r, Jt, Js, cost, status, iters, history)


# --------------------------------------------------------------------------- covariance, hat matrix
@dataclass(frozen=True)
class SchurCovariance:
    """Cofactor matrices (a-priori, i.e. for sigma0 = 1) from the Schur structure.

    Qss (p, p) system parameters; Qtt (m, b, b) point blocks (cross-covariance between
    points is not formed); E = C^-1 N_ts (m, b, p) so that Q_ts,j = -E_j Qss;
    Cinv (m, b, b). Multiply by s0^2 for the a-posteriori covariance.
    """

    Qss: np.ndarray
    Qtt: np.ndarray
    E: np.ndarray
    Cinv: np.ndarray


def schur_covariance(Jt: np.ndarray, Js: np.ndarray, w: np.ndarray,
                     constraints: np.ndarray | None = None) -> SchurCovariance:
    """Cofactor blocks of all unknowns, vectorised over points (no batch axis).

    ``constraints`` (p, c): datum constraints G^T dtheta = 0 for a rank-deficient
    system (see :func:`constrained_inverse`); None for a minimally constrained system.
    Q_tt,j = C_j^-1 + E_j Qss E_j^T.
    """
    r0 = np.zeros(Jt.shape[:-1])
    blocks = normal_blocks(r0, w, Jt, Js)
    Nred, _b, Cinv, E, _Cb = reduce_normal(blocks)
    if constraints is None:
        d = np.sqrt(np.clip(np.diag(Nred), 1e-300, None))
        Qss = np.linalg.inv(Nred / d[:, None] / d[None, :]) / d[:, None] / d[None, :]
        Qss = 0.5 * (Qss + Qss.T)
    else:
        Qss = constrained_inverse(Nred, constraints)
    Qtt = Cinv + E @ Qss @ np.swapaxes(E, -1, -2)
    return SchurCovariance(Qss, Qtt, E, Cinv)


def hat_diagonal(Jt: np.ndarray, Js: np.ndarray, w: np.ndarray, cov: SchurCovariance
                 ) -> np.ndarray:
    """Diagonal of W J Q J^T (m, K): h = w (u^T C^-1 u + z^T Qss z), z = s - E^T u.

    ``u`` = Jt row, ``s`` = Js row of an observation; redundancy numbers are 1 - h.
    Slots with w = 0 get h = 0 (their 'redundancy' 1 is meaningless; mask them).
    """
    ht = np.einsum("mkb,mbc,mkc->mk", Jt, cov.Cinv, Jt)
    z = Js - Jt @ cov.E
    hs = np.einsum("mkp,pq,mkq->mk", z, cov.Qss, z, optimize=True)
    return w * (ht + hs)


def condition_number(N: np.ndarray) -> float:
    """Condition number of a Jacobi-scaled symmetric matrix (inf if not positive definite)."""
    d = np.sqrt(np.clip(np.diag(N), 1e-300, None))
    ev = np.linalg.eigvalsh(N / d[:, None] / d[None, :])
    if ev[0] <= 0:
        return float("inf")
    return float(ev[-1] / ev[0])
