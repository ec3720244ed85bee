"""Lean single-problem Schur Levenberg-Marquardt for the self-calibration.

The same algorithm as :func:`metrology.adjustment.schur.schur_lm` (Gauss-Newton with
Marquardt damping, 3x3 target blocks eliminated by the Schur complement), specialised to
*one* multilateration problem so that a small network (4 stations x 20 targets: 80
readings, 69 unknowns) is not dominated by numpy's per-call overhead:

* one preallocated *augmented* design array ``A`` (m, K, 3 + p + 1): per target the
  sqrt(w)-weighted derivatives w.r.t. the target (3 columns), the system parameters (p
  columns) and the weighted residual (1 column), one row per observation slot (so the
  unit vectors are written in one contiguous pass); structural zeros are written once,
  every iteration fills the non-zero pattern in place;
* one batched product gives every target's [C_j | N_ts,j | b_t,j] and one BLAS product
  the summed [[N_ss, b_s], [., v^T W v]]; the Schur complement of that augmented matrix is
  the reduced system and its right-hand side at once;
* 3x3 inverses by the adjugate (batched over targets), LAPACK ``dposv`` for the reduced
  (p x p) system, no Python loop over targets;
* the factorisation at the returned point is kept (:class:`FastFit`): the covariance,
  redundancy numbers and w-tests then cost a few products and no re-evaluation
  (:func:`fast_statistics`).

Memory and work per iteration are linear in m, so the path is used for every size.
Conventions as in :mod:`metrology.adjustment.schur`: residuals v = observed - computed,
Jacobians of *computed*, weights w = 1/sigma^2, convergence when the largest step is at
most ``xtol * (xtol + max |unknown|)`` or the predicted / achieved cost reduction is at
most ``ftol * cost``; status codes of :data:`metrology.adjustment.schur.TERMINATION`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.linalg import lapack

_dposv = lapack.dposv

# adjugate of a 3x3 matrix flattened row-major: adj[k] = x[i0] x[i1] - x[i2] x[i3]
_ADJ = np.array([[4, 2, 1, 5, 0, 2, 3, 1, 0],
                 [8, 7, 5, 6, 8, 3, 7, 6, 4],
                 [5, 1, 2, 3, 2, 0, 4, 0, 1],
                 [7, 8, 4, 8, 6, 5, 6, 7, 3]])


def inv3(C: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverses of 3x3 matrices (m, 3, 3) by the adjugate, in a handful of numpy calls.

    Returns (inverse (m, 3, 3), det (m,), ok (m,)); ``ok`` is False where the block is
    singular (det <= 1e-14 x |product of the diagonal|); the inverse is not usable there.
    """
    m = C.shape[0]
    X = C.reshape(m, 9)
    P = X.take(_ADJ, axis=1)
    adj = P[:, 0] * P[:, 1]
    adj -= P[:, 2] * P[:, 3]
    det = np.einsum("mk,mk->m", X[:, :3], adj[:, ::3])
    ok = det > 1e-14 * np.abs(X[:, 0] * X[:, 4] * X[:, 8])
    with np.errstate(divide="ignore", invalid="ignore"):
        adj /= det[:, None]
    return adj.reshape(m, 3, 3), det, ok


def _inv3_fast(C: np.ndarray) -> np.ndarray:
    """:func:`inv3` without the regularity test (inside the iteration; a singular block
    shows up as a non-finite or useless step, which the caller rejects)."""
    m = C.shape[0]
    X = C.reshape(m, 9)
    P = X.take(_ADJ, axis=1)
    adj = P[:, 0] * P[:, 1]
    adj -= P[:, 2] * P[:, 3]
    adj /= np.einsum("mk,mk->m", X[:, :3], adj[:, ::3])[:, None]
    return adj.reshape(m, 3, 3)


@lru_cache(maxsize=64)
def _structure(n: int, cols: tuple[int, ...]):
    """Index arrays of the design for n stations and estimated columns ``cols``."""
    c = np.array(cols)
    p = len(c)
    st = c < 3 * n
    nst = int(st.sum())
    if np.any(np.diff(c) <= 0) or not st[:nst].all() or st[nst:].any():
        raise ValueError("cols must be increasing with the home columns last")
    st_rows = 3 + np.arange(p)[st]
    st_i = c[st] // 3
    st_c = c[st] % 3
    h_c = c[~st] - 3 * n
    h_all = bool(np.array_equal(h_c, np.arange(3)))
    out = (c, p, st_rows, st_i, st_i * 3 + st_c, h_c, h_all, slice(3 + nst, 3 + p),
           np.eye(p))
    for a in out:
        if isinstance(a, np.ndarray):
            a.flags.writeable = False
    return out


@dataclass
class FastFit:
    """Outcome of :func:`fast_lm` with the Schur factors at the returned point.

    q (3n + 3,) full system vector; T (m, 3) targets; r (m, K) residuals (0 where unused);
    A (m, K, 3 + p + 1) weighted augmented design (observation-major); Cinv (m, 3, 3)
    inverse target blocks; X = Cinv [N_ts | b_t] (m, 3, p + 1); Nred (p, p) undamped
    reduced normal matrix; u (m, n, 3) unit vectors station -> target; rho0 (n,) dead
    paths |P_0 - B_i|; cost v^T W v; history (iteration, cost, step).
    """

    q: np.ndarray
    T: np.ndarray
    r: np.ndarray
    A: np.ndarray
    Cinv: np.ndarray
    X: np.ndarray
    Nred: np.ndarray
    u: np.ndarray
    rho0: np.ndarray
    cost: float
    status: int
    iterations: int
    history: list[tuple[int, float, float]]

    @property
    def E(self) -> np.ndarray:
        """C^-1 N_ts (m, 3, p)."""
        return self.X[:, :, :-1]

    @property
    def converged(self) -> bool:
        return self.status > 0


class FastProblem:
    """Structure of one self-calibration problem.

    y (m, K) observations (relative lengths, then absolute distances if ``absolute``; NaN
    where absent), w (m, K) weights 1/sigma^2 (0 = unused slot), n stations, cols the
    estimated columns of q = [B_1..B_n, P_0] in increasing order (home columns last).

    Internally the unknowns live in one state vector z = [B_1..B_n, P_1..P_m, P_0]
    (3n + 3m + 3,) so that targets and home point share the distance computations.
    The augmented design is held observation-major: A (m, K, 3 + p + 1), per slot the
    weighted target derivatives, system derivatives and weighted residual.
    """

    def __init__(self, y: np.ndarray, w: np.ndarray, n: int, absolute: bool,
                 cols: np.ndarray):
        m, K = y.shape
        self.m, self.K, self.n, self.absolute = m, K, n, absolute
        self.valid = valid = w > 0
        self.all_valid = all_valid = bool(valid.all())
        self.y0 = y if all_valid else np.where(valid, y, 0.0)
        self.w = w
        self.sw = sw = np.sqrt(w)
        (self.cols, self.p, self.st_rows, self.st_i, self.st_flat, self.h_c, self.h_all,
         self.h_rows, self.eye_p) = _structure(n, tuple(int(c) for c in cols))
        p = self.p
        nst = self.st_i.size
        self.sw_st = sw[:, self.st_i]
        self.swn3 = sw[:, :n, None]
        self.nswn3 = -self.swn3
        # flat positions (within one target's (K, p + 4) block) of the station entries
        self.st_fidx = self.st_i * (p + 4) + 3 + np.arange(nst)
        if absolute:
            self.nsw_st_abs = -sw[:, n + self.st_i]
            self.swa3 = sw[:, n:, None]
            self.st_fidx_abs = (n + self.st_i) * (p + 4) + 3 + np.arange(nst)
        # z index of each estimated parameter: stations as in q, home after the targets
        self.z_theta = np.where(self.cols < 3 * n, self.cols, self.cols + 3 * m)
        self.z_targets = slice(3 * n, 3 * n + 3 * m)
        self.A = np.zeros((m, K, p + 4))
        self.Af = self.A.reshape(m, K * (p + 4))
        self.A2 = self.A.reshape(m * K, p + 4)
        # all readings present with one weight per kind: C_j = (w_rel + w_abs) G_j
        self.uniform_weight = 0.0
        if all_valid:
            wr = w[:, :n] if absolute else w
            lo, hi = float(wr.min()), float(wr.max())
            if lo == hi:
                if not absolute:
                    self.uniform_weight = lo
                else:
                    wa = w[:, n:]
                    la, ha = float(wa.min()), float(wa.max())
                    if la == ha:
                        self.uniform_weight = lo + la

    # ---------------------------------------------------------------- state
    def state(self, q: np.ndarray, T: np.ndarray) -> np.ndarray:
        n = self.n
        return np.concatenate([q[:3 * n], np.asarray(T, float).reshape(-1), q[3 * n:]])

    def q_of(self, z: np.ndarray) -> np.ndarray:
        n = self.n
        return np.concatenate([z[:3 * n], z[3 * n + 3 * self.m:]])

    def targets_of(self, z: np.ndarray) -> np.ndarray:
        return z[self.z_targets].reshape(self.m, 3)

    # ---------------------------------------------------------------- model
    def evaluate(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Residuals (m, K), unit vectors station -> point (m + 1, n, 3) (last row: home),
        distances (m + 1, n) (last row: dead paths)."""
        n = self.n
        dT = z[3 * n:].reshape(-1, 1, 3) - z[:3 * n].reshape(n, 3)
        d = np.sqrt(np.einsum("mni,mni->mn", dT, dT))
        dT /= d[..., None]
        m = self.m
        if self.absolute:
            dm = d[:m]
            r = self.y0 - np.concatenate([dm - d[m], dm], axis=1)
        else:
            r = self.y0 - d[:m]
            r += d[m]
        return r, dT, d

    def design(self, r: np.ndarray, u: np.ndarray, rw: np.ndarray | None = None
               ) -> np.ndarray:
        """Fill and return the weighted augmented design A (m, K, 3 + p + 1); ``rw`` the
        weighted residuals r sqrt(w) if already computed."""
        n = self.n
        m = self.m
        A = self.A
        um = u[:m]
        np.multiply(um, self.swn3, out=A[:, :n, :3])
        g = u.reshape(m + 1, -1).take(self.st_flat, axis=1)
        V = g[m] - g[:m]
        V *= self.sw_st
        self.Af[:, self.st_fidx] = V
        u0 = u[m] if self.h_all else u[m][:, self.h_c]
        np.multiply(u0, self.nswn3, out=A[:, :n, self.h_rows])
        if self.absolute:
            np.multiply(um, self.swa3, out=A[:, n:, :3])
            self.Af[:, self.st_fidx_abs] = g[:m] * self.nsw_st_abs
        if rw is None:
            np.multiply(r, self.sw, out=A[:, :, -1])
        else:
            A[:, :, -1] = rw
        return A

    def normals(self, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-target [C | N_ts | b_t] (m, 3, 3 + p + 1) and the summed system block
        [[N_ss, b_s], [b_s^T, v^T W v]] (p + 1, p + 1)."""
        M3 = A[:, :, :3].transpose(0, 2, 1) @ A
        A2 = self.A2
        return M3, (A2.T @ A2)[3:, 3:]

    def reduce(self, M3: np.ndarray, S: np.ndarray, lam: float = 0.0):
        """Schur complement of the augmented normal matrix (Marquardt damping ``lam``).

        Returns (Cinv (m, 3, 3), X = Cinv [N_ts | b_t] (m, 3, p + 1),
        R = [[N_red, b_red], [., v^T W v - b_t^T C^-1 b_t]] (p + 1, p + 1)).
        """
        p = self.p
        C = M3[:, :, :3]
        if lam > 0:
            C = C.copy()
            C.reshape(-1, 9)[:, ::4] *= 1.0 + lam
            S = S.copy()
            S.reshape(-1)[: p * (p + 2): p + 2] *= 1.0 + lam
        Cinv = _inv3_fast(C)
        Nts = M3[:, :, 3:]
        X = Cinv @ Nts
        R = S - Nts.reshape(-1, p + 1).T @ X.reshape(-1, p + 1)
        return Cinv, X, R


def fast_lm(prob: FastProblem, q0: np.ndarray, T0: np.ndarray, *, max_iterations: int = 100,
            xtol: float = 1e-10, ftol: float = 1e-12,
            check_start: Callable[[np.ndarray, np.ndarray], None] | None = None,
            lam0: float = 0.0) -> FastFit:
    """Levenberg-Marquardt from (q0 (3n + 3,), T0 (m, 3)); see the module docstring.

    Gauss-Newton steps (lambda = 0) while they reduce the cost, Marquardt damping
    (lambda * diag N, from 1e-6 growing x10) after a rejected step.  ``check_start(N, ok)``
    is called with the undamped reduced normal matrix and the per-target regularity at
    the start values (it may raise).  ``lam0`` > 0 damps from the first step (start
    values known to be poor).
    """
    p = prob.p
    m = prob.m
    zt = prob.z_theta
    sw = prob.sw
    z = prob.state(q0, T0)
    r, u, d = prob.evaluate(z)
    A = prob.design(r, u)
    rw = A[:, :, -1]
    cost = float(np.vdot(rw, rw))
    history: list[tuple[int, float, float]] = [(0, cost, float("nan"))]
    M3, S = prob.normals(A)
    lam = lam0
    status = 0
    Cinv = X = R = None
    fresh = False  # Cinv, X, R are the undamped factors at the current point
    size = float(np.abs(z).max())
    dz = np.zeros_like(z)  # the step in the state layout (zero at fixed parameters)
    dzT = dz[prob.z_targets].reshape(m, 3)
    e = np.ones(p + 1)  # [-dth, 1]
    it = 0
    for it in range(1, max_iterations + 1):
        if it == 1:
            Cinv, _det, okb = inv3(M3[:, :, :3])
            Nts = M3[:, :, 3:]
            X = Cinv @ Nts
            R = S - Nts.reshape(-1, p + 1).T @ X.reshape(-1, p + 1)
            if check_start is not None:
                check_start(R[:p, :p], okb)
            if lam > 0:
                Cinv, X, R = prob.reduce(M3, S, lam)
        else:
            Cinv, X, R = prob.reduce(M3, S, lam)
        _c, dth, info = _dposv(R[:p, :p], R[:p, p])
        if info == 0:
            dz[zt] = dth
            np.negative(dth, out=e[:p])
            np.matmul(X, e, out=dzT)  # X[:, :, p] - X[:, :, :p] @ dth
            step = float(np.abs(dz).max())
            ok = step < np.inf
        else:
            ok = False
        if not ok:
            history.append((it, cost, float("nan")))
            if lam > 1e6:
                status = -1
                break
            lam = max(lam * 10.0, 1e-6)
            continue
        if step <= 1e-4 * size:
            size = float(np.abs(z).max())
            predicted = float(dth @ S[:p, p] + np.vdot(dzT, M3[:, :, -1]))
            if step <= xtol * (xtol + size) or predicted <= ftol * cost:
                # at the minimum (the step is at round-off level): keep the current point
                status = 1 if step <= xtol * (xtol + size) else 2
                history.append((it, cost, step))
                fresh = lam == 0.0
                break
        z_new = z + dz
        r2, u2, d2 = prob.evaluate(z_new)
        rw2 = r2 * sw
        cost2 = float(np.vdot(rw2, rw2))
        if cost2 <= cost:  # False for NaN
            reduction = cost - cost2
            z, r, u, d, cost = z_new, r2, u2, d2, cost2
            A = prob.design(r, u, rw2)
            M3, S = prob.normals(A)
            lam = 0.0 if lam < 1e-9 else lam * 0.1
            history.append((it, cost, step))
            if reduction <= ftol * cost:
                status = 2
                break
        else:
            history.append((it, cost, step))
            if cost2 < np.inf and abs(cost - cost2) <= 1e-12 * abs(cost):
                status = 1  # rejected only at round-off level: at the minimum
                break
            lam = max(lam * 10.0, 1e-6)
            if lam > 1e12:
                status = 2
                break
    if not fresh:
        Cinv, X, R = prob.reduce(M3, S, 0.0)
    if not prob.all_valid:
        r = np.where(prob.valid, r, 0.0)
    return FastFit(prob.q_of(z), prob.targets_of(z).copy(), r, A, Cinv, X, R[:p, :p],
                   u[:m], d[m], cost, status, it, history)


@dataclass
class FastStatistics:
    """Cofactors and residual statistics at a :class:`FastFit` (sigma0 = 1).

    Qss (p, p); Qtt (m, 3, 3); h (m, K) diagonal of the hat matrix W J Q J^T (0 where
    unused); rw (m, K) weighted residuals v sqrt(w) (0 where unused); pdop (m,) of the
    targets (all stations, unit weights).
    """

    Qss: np.ndarray
    Qtt: np.ndarray
    h: np.ndarray
    rw: np.ndarray
    pdop: np.ndarray


def fast_statistics(prob: FastProblem, fit: FastFit) -> FastStatistics:
    """Covariance blocks, hat-matrix diagonal and PDOP from the kept Schur factors.

    Q_ss = N_red^-1 (Cholesky), Q_tt,j = C_j^-1 + E_j Q_ss E_j^T and, per observation
    with weighted target / system rows a_t, a_s: h = a_t^T C^-1 a_t + z^T Q_ss z,
    z = a_s - E^T a_t (the diagonal of W J Q J^T without forming J or Q).
    """
    N = fit.Nred
    p = N.shape[0]
    _c, Qss, info = _dposv(N, prob.eye_p)
    if info != 0:  # singular: the caller's condition test reports it
        Qss = np.linalg.pinv(N)
    Qss = 0.5 * (Qss + Qss.T)
    E = fit.X[:, :, :p]
    Et = E.transpose(0, 2, 1)
    Cinv = fit.Cinv
    Qtt = Cinv + (E @ Qss) @ Et
    A = fit.A
    at = A[:, :, :3]
    Z = A[:, :, 3:3 + p] - at @ E
    h = np.einsum("mkp,mkp->mk", Z @ Qss, Z)
    h += np.einsum("mki,mki->mk", at @ Cinv, at)
    if prob.uniform_weight:
        # C_j = w G_j with G_j = sum_i u u^T over all stations: PDOP from C^-1 directly
        tr = np.einsum("mii->m", Cinv)
        pd = np.sqrt(np.abs(tr * prob.uniform_weight))
    else:
        u = fit.u
        Ginv, _det, okg = inv3(u.transpose(0, 2, 1) @ u)
        pd = np.sqrt(np.abs(np.einsum("mii->m", Ginv)))
        if not okg.all():
            pd = np.where(okg, pd, np.inf)
    return FastStatistics(Qss, Qtt, h, A[:, :, -1].copy(), pd)


def frozen_newton(y: np.ndarray, w: np.ndarray, n: int, absolute: bool, cols: np.ndarray,
                  q: np.ndarray, T: np.ndarray, Qss: np.ndarray, E: np.ndarray,
                  Cinv: np.ndarray, *, xtol: float = 1e-10, max_iterations: int = 8
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Re-solve N perturbed copies of one problem near its solution (Monte Carlo trials).

    y (N, m, K) perturbed observations (NaN where absent), w (m, K) weights; the trials
    start at the reference solution q (3n + 3,), T (m, 3), whose Schur factors (Qss (p, p)
    = N_red^-1, E = C^-1 N_ts (m, 3, p), Cinv (m, 3, 3)) are *shared*: every trial iterates

        x <- x + N_ref^-1 J(x)^T W r(x)

    with its own exact residuals and gradient but the normal matrix frozen at the reference
    solution (shared matrices, no per-trial factorisation). The fixed point is the trial's
    own least-squares solution (gradient zero); for the small perturbations of a Monte
    Carlo the contraction per iteration is ~|dx| / distance (1e-5 here), so 2-3 iterations
    reach the step tolerance ``xtol * (xtol + max|x|)``.

    Internally the trials are the *last* axis (targets x stations x coordinates x trials):
    every elementwise operation then runs over long contiguous rows instead of 3-element
    ones, and the shared matrices multiply all trials in one BLAS call.
    Returns (theta (N, p), targets (N, m, 3), status (N,) 1 converged / 0 not,
    iterations (N,)).
    """
    Nt, m, _K = y.shape
    cols = np.asarray(cols)
    p = cols.size
    yT = np.ascontiguousarray(np.moveaxis(y, 0, -1))  # (m, K, N)
    valid = np.isfinite(yT)
    y0 = np.where(valid, yT, 0.0)
    wv = np.where(valid, w[..., None], 0.0)
    qf = np.repeat(q[:, None], Nt, axis=1)  # (3n + 3, N)
    P = np.repeat(T[:, :, None], Nt, axis=2)  # (m, 3, N)
    status = np.zeros(Nt, dtype=int)
    iters = np.zeros(Nt, dtype=int)
    size = float(max(np.abs(q[cols]).max(), np.abs(T).max()))
    tol = xtol * (xtol + size)
    Ef = E.reshape(m * 3, p)  # target rows x system columns
    idx = np.arange(Nt)
    for it in range(1, max_iterations + 1):
        full = idx.size == Nt
        qa = qf if full else qf[:, idx]
        Pa = P if full else P[:, :, idx]
        S = qa[:3 * n].reshape(n, 3, -1)
        H = qa[3 * n:]
        u = Pa[:, None] - S[None]  # (m, n, 3, Na): station -> target, then unit vectors
        d = np.sqrt(np.einsum("mnia,mnia->mna", u, u))
        u /= d[:, :, None]
        d0v = H[None] - S  # (n, 3, Na)
        rho0 = np.sqrt(np.einsum("nia,nia->na", d0v, d0v))
        u0 = d0v / rho0[:, None]
        computed = d - rho0[None]
        if absolute:
            computed = np.concatenate([computed, d], axis=1)
        wr = (y0 if full else y0[:, :, idx]) - computed
        wr *= wv if full else wv[:, :, idx]
        wrel = wr[:, :n]
        # relative and absolute readings of a pair share the unit vector: one product
        wsum = wrel + wr[:, n:] if absolute else wrel
        wu = np.multiply(wsum[:, :, None], u, out=u)  # (m, n, 3, Na); overwrites u
        bt = wu.sum(axis=1)  # (m, 3, Na): targets' gradients
        u0sr = u0 * wrel.sum(axis=0)[:, None]  # (n, 3, Na)
        gB = u0sr - wu.sum(axis=0)  # stations' gradients
        gH = -u0sr.sum(axis=0)  # (3, Na): home point's gradient
        gq = np.concatenate([gB.reshape(3 * n, -1), gH])
        btf = bt.reshape(m * 3, -1)
        bred = gq[cols] - Ef.T @ btf
        dth = Qss @ bred  # (p, Na)
        dP = Cinv @ bt  # (m, 3, Na)
        dP -= (Ef @ dth).reshape(m, 3, -1)
        step = np.maximum(np.abs(dth).max(axis=0), np.abs(dP).reshape(m * 3, -1).max(axis=0))
        iters[idx] = it
        done = step <= tol
        status[idx[done]] = 1
        upd = ~done & np.isfinite(step)
        sel = idx[upd]
        qf[cols[:, None], sel[None, :]] += dth[:, upd]
        P[:, :, sel] += dP[:, :, upd]
        idx = sel
        if idx.size == 0:
            break
    return np.ascontiguousarray(qf[cols].T), np.ascontiguousarray(np.moveaxis(P, -1, 0)), \
        status, iters
