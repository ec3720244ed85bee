"""Lean single-problem Schur Levenberg-Marquardt for the self-calibration.

The same algorithm as :func:`metrology.adjustment.schur.schur_lm` (Gauss-Newton with
Marquardt damping, 3x3 target blocks eliminated by the Schur complement), specialised to
*one* multilateration problem so that a small network (4 stations x 20 targets: 80
readings, 69 unknowns) is not dominated by numpy's per-call overhead:

* one preallocated *augmented* design array ``A`` (m, 3 + p + 1, K): per target the
  sqrt(w)-weighted derivatives w.r.t. the target (3 rows), the system parameters (p rows)
  and the weighted residual (1 row), one column per observation slot; structural zeros are
  written once, every iteration fills the non-zero pattern in place;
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
    P = X[:, _ADJ]
    adj = P[:, 0] * P[:, 1]
    adj -= P[:, 2] * P[:, 3]
    det = np.einsum("mk,mk->m", X[:, :3], adj[:, ::3])
    ok = det > 1e-14 * np.abs(X[:, 0] * X[:, 4] * X[:, 8])
    with np.errstate(divide="ignore", invalid="ignore"):
        adj /= det[:, None]
    return adj.reshape(m, 3, 3), det, ok


@dataclass
class FastFit:
    """Outcome of :func:`fast_lm` with the Schur factors at the returned point.

    q (3n + 3,) full system vector; T (m, 3) targets; r (m, K) residuals (0 where unused);
    A (m, 3 + p + 1, K) weighted augmented design; Cinv (m, 3, 3) inverse target blocks;
    X = Cinv [N_ts | b_t] (m, 3, p + 1); Nred (p, p) undamped reduced normal matrix;
    u (m, n, 3) unit vectors station -> target; rho0 (n,) dead paths |P_0 - B_i|;
    cost v^T W v; history (iteration, cost, step); start_N the reduced normal matrix at
    the start values (None if the first factorisation failed).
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
    """

    def __init__(self, y: np.ndarray, w: np.ndarray, n: int, absolute: bool,
                 cols: np.ndarray):
        m, K = y.shape
        self.m, self.K, self.n, self.absolute = m, K, n, absolute
        self.valid = w > 0
        self.all_valid = bool(self.valid.all())
        self.y0 = np.where(self.valid, y, 0.0)
        self.w = w
        self.sw = np.sqrt(w)
        self.swT = self.sw[:, None, :]
        cols = np.asarray(cols)
        self.cols = cols
        p = len(cols)
        self.p = p
        pos = np.arange(p)
        st = cols < 3 * n
        if np.any(np.diff(cols) <= 0) or np.any(~st[:st.sum()]) or np.any(st[st.sum():]):
            raise ValueError("cols must be increasing with the home columns last")
        self.st_rows = 3 + pos[st]
        self.st_i = cols[st] // 3
        self.st_c = cols[st] % 3
        self.h_c = cols[~st] - 3 * n
        nh = len(self.h_c)
        self.h_rows = slice(3 + p - nh, 3 + p)
        self.sw_st = self.sw[:, self.st_i]
        if absolute:
            self.sw_st_abs = self.sw[:, n + self.st_i]
        self.A = np.zeros((m, 3 + p + 1, K))

    def evaluate(self, q: np.ndarray, T: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Residuals (m, K), unit vectors (m, n, 3), home unit vectors (n, 3), dead paths."""
        n = self.n
        S = q[:3 * n].reshape(n, 3)
        dT = T[:, None, :] - S
        d = np.sqrt(np.einsum("mni,mni->mn", dT, dT))
        u = dT / d[..., None]
        d0v = q[3 * n:] - S
        rho0 = np.sqrt(np.einsum("ni,ni->n", d0v, d0v))
        u0 = d0v / rho0[:, None]
        if self.absolute:
            r = self.y0 - np.concatenate([d - rho0, d], axis=1)
        else:
            r = self.y0 - d
            r += rho0
        return r, u, u0, rho0

    def design(self, r: np.ndarray, u: np.ndarray, u0: np.ndarray) -> np.ndarray:
        """Fill and return the weighted augmented design A (m, 3 + p + 1, K)."""
        n = self.n
        A = self.A
        ut = u.transpose(0, 2, 1)
        np.multiply(ut, self.swT[:, :, :n], out=A[:, 0:3, :n])
        V = u0 - u
        A[:, self.st_rows, self.st_i] = V[:, self.st_i, self.st_c] * self.sw_st
        np.multiply(-u0.T[self.h_c], self.swT[:, :, :n], out=A[:, self.h_rows, :n])
        if self.absolute:
            np.multiply(ut, self.swT[:, :, n:], out=A[:, 0:3, n:])
            A[:, self.st_rows, n + self.st_i] = -u[:, self.st_i, self.st_c] * self.sw_st_abs
        np.multiply(r, self.sw, out=A[:, -1, :])
        return A

    def normals(self, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-target [C | N_ts | b_t] (m, 3, p + 2 + ...) and the summed system block."""
        M3 = A[:, :3] @ A.transpose(0, 2, 1)
        As = A[:, 3:].transpose(1, 0, 2).reshape(self.p + 1, -1)
        return M3, As @ As.T

    def reduce(self, M3: np.ndarray, S: np.ndarray, lam: float = 0.0):
        """Schur complement of the augmented normal matrix (Marquardt damping ``lam``).

        Returns (Cinv (m, 3, 3), X = Cinv [N_ts | b_t] (m, 3, p + 1),
        R = [[N_red, b_red], [., v^T W v - b_t^T C^-1 b_t]] (p + 1, p + 1), ok (m,)).
        """
        p = self.p
        C = M3[:, :, :3]
        if lam > 0:
            C = C.copy()
            C.reshape(-1, 9)[:, ::4] *= 1.0 + lam
            S = S.copy()
            S.reshape(-1)[: p * (p + 2): p + 2] *= 1.0 + lam
        Cinv, _det, okb = inv3(C)
        Nts = M3[:, :, 3:]
        X = Cinv @ Nts
        R = S - Nts.reshape(-1, p + 1).T @ X.reshape(-1, p + 1)
        return Cinv, X, R, okb


def fast_lm(prob: FastProblem, q0: np.ndarray, T0: np.ndarray, *, max_iterations: int = 100,
            xtol: float = 1e-10, ftol: float = 1e-12,
            check_start: Callable[[np.ndarray, np.ndarray], None] | None = None) -> FastFit:
    """Levenberg-Marquardt from (q0 (3n + 3,), T0 (m, 3)); see the module docstring.

    Gauss-Newton steps (lambda = 0) while they reduce the cost, Marquardt damping
    (lambda * diag N, from 1e-6 growing x10) after a rejected step.  ``check_start(N, ok)``
    is called with the undamped reduced normal matrix and the per-target regularity at
    the start values (it may raise).
    """
    p = prob.p
    cols = prob.cols
    q = np.array(q0, dtype=float)
    T = np.array(T0, dtype=float)
    r, u, u0, rho0 = prob.evaluate(q, T)
    A = prob.design(r, u, u0)
    rw = A[:, -1, :]
    cost = float(np.vdot(rw, rw))
    history: list[tuple[int, float, float]] = [(0, cost, float("nan"))]
    M3, S = prob.normals(A)
    lam = 0.0
    status = 0
    Cinv = X = R = None
    fresh = False  # Cinv, X, R are the undamped factors at the current point
    size = max(float(np.abs(q[cols]).max()), float(np.abs(T).max()))
    it = 0
    for it in range(1, max_iterations + 1):
        Cinv, X, R, okb = prob.reduce(M3, S, lam)
        if it == 1 and check_start is not None:
            check_start(R[:p, :p], okb)
        ok = bool(okb.all())
        if ok:
            _c, dth, info = _dposv(R[:p, :p], R[:p, p])
            ok = info == 0
        if ok:
            dP = X[:, :, p] - X[:, :, :p] @ dth
            step = max(float(np.abs(dth).max()), float(np.abs(dP).max()))
            ok = step < np.inf
        if not ok:
            history.append((it, cost, float("nan")))
            if lam > 1e6:
                status = -1
                break
            lam = max(lam * 10.0, 1e-6)
            continue
        if step <= 1e-4 * size:
            size = max(float(np.abs(q[cols]).max()), float(np.abs(T).max()))
            predicted = float(dth @ S[:p, p] + np.vdot(dP, M3[:, :, -1]))
            if step <= xtol * (xtol + size) or predicted <= ftol * cost:
                # at the minimum (the step is at round-off level): keep the current point
                status = 1 if step <= xtol * (xtol + size) else 2
                history.append((it, cost, step))
                fresh = lam == 0.0
                break
        q_new = q.copy()
        q_new[cols] += dth
        T_new = T + dP
        r2, u2, u02, rho02 = prob.evaluate(q_new, T_new)
        rw2 = r2 * prob.sw
        cost2 = float(np.vdot(rw2, rw2))
        if cost2 <= cost:  # False for NaN
            reduction = cost - cost2
            q, T, r, u, u0, rho0, cost = q_new, T_new, r2, u2, u02, rho02, cost2
            A = prob.design(r, u, u0)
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
        Cinv, X, R, _okb = prob.reduce(M3, S, 0.0)
    if not prob.all_valid:
        r = np.where(prob.valid, r, 0.0)
    return FastFit(q, T, r, A, Cinv, X, R[:prob.p, :prob.p], u, rho0, cost, status, it,
                   history)


@dataclass
class FastStatistics:
    """Cofactors and residual statistics at a :class:`FastFit` (sigma0 = 1).

    Qss (p, p); Qtt (m, 3, 3); h (m, K) diagonal of the hat matrix W J Q J^T (0 where
    unused); rw (m, K) weighted residuals v sqrt(w); pdop (m,) of the targets.
    """

    Qss: np.ndarray
    Qtt: np.ndarray
    h: np.ndarray
    rw: np.ndarray
    pdop: np.ndarray


def fast_statistics(fit: FastFit) -> FastStatistics:
    """Covariance blocks, hat-matrix diagonal and PDOP from the kept Schur factors."""
    N = fit.Nred
    p = N.shape[0]
    d = np.sqrt(N.diagonal())
    Ns = N / np.multiply.outer(d, d)
    _c, Qs, info = _dposv(Ns, np.eye(p))
    if info != 0:
        Qs = np.linalg.pinv(Ns)
    Qss = Qs / np.multiply.outer(d, d)
    Qss = 0.5 * (Qss + Qss.T)
    E = fit.X[:, :, :p]
    EQ = E @ Qss
    Qtt = fit.Cinv + EQ @ E.transpose(0, 2, 1)
    A = fit.A
    at = A[:, :3]
    Z = A[:, 3:3 + p] - E.transpose(0, 2, 1) @ at
    h = np.einsum("mpk,mpk->mk", Z, Qss @ Z)
    h += np.einsum("mik,mik->mk", at, fit.Cinv @ at)
    u = fit.u
    G = u.transpose(0, 2, 1) @ u
    Ginv, det, okg = inv3(G)
    pd = np.sqrt(np.abs(np.einsum("mii->m", Ginv)))
    if not okg.all():
        pd = np.where(okg, pd, np.inf)
    return FastStatistics(Qss, Qtt, h, A[:, -1, :].copy(), pd)
