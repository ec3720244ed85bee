"""Lean single-problem Schur Levenberg-Marquardt for the self-calibration (any size).

The same algorithm as :func:`metrology.adjustment.schur.schur_lm` (Gauss-Newton with
Marquardt damping, 3x3 target blocks eliminated), specialised to one multilateration
problem so that a small network (4 stations x 20 targets: 80 readings) is not dominated by
numpy's per-call overhead:

* one preallocated *augmented* design array ``A`` (m, 3 + p + 1, K): per target the
  sqrt(w)-weighted Jacobian rows w.r.t. the target (3), the system parameters (p) and the
  weighted residual (1), one column per observation slot; the structure (zeros, home-point
  rows) is written once;
* one batched product gives every target's [C_j | N_ts,j | b_t,j] and one BLAS product the
  summed [N_ss | b_s; . | v^T W v]; the Schur complement of the augmented matrix is the
  reduced system *and* its right-hand side at once;
* explicit 3x3 inverses (adjugate, batched over targets), LAPACK ``dposv`` for the small
  reduced system;
* the factorisation at the converged point is kept (:class:`FastFit`), so the covariance,
  the redundancy numbers and the w-tests cost a few more products and no re-evaluation.

Conventions as in :mod:`metrology.adjustment.schur`: residuals v = observed - computed,
Jacobians of *computed*, weights 1/sigma^2, convergence when the largest step is below
``xtol * (xtol + max |unknown|)`` or the predicted cost reduction is below ``ftol * cost``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

_dposv = lapack.dposv

# adjugate of a 3x3 matrix flattened row-major: adj[k] = x[I0[k]] x[I1[k]] - x[I2[k]] x[I3[k]]
_ADJ = np.array([[4, 2, 1, 5, 0, 2, 3, 1, 0],
                 [8, 7, 5, 6, 8, 3, 7, 6, 4],
                 [5, 1, 2, 3, 2, 0, 4, 0, 1],
                 [7, 8, 4, 8, 6, 5, 6, 7, 3]])


def inv3(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses of 3x3 matrices (m, 3, 3) by the adjugate (few numpy calls).

    Returns (inverse (m, 3, 3), ok (m,)); ok is False where the block is singular
    (det <= 1e-14 x the product of the diagonal), and the inverse there is not usable.
    """
    m = C.shape[0]
    X = C.reshape(m, 9)
    P = X[:, _ADJ]
    adj = P[:, 0] * P[:, 1] - P[:, 2] * P[:, 3]
    det = np.einsum("mk,mk->m", X[:, :3], adj[:, ::3])
    ok = det > 1e-14 * np.abs(X[:, 0] * X[:, 4] * X[:, 8])
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = adj / det[:, None]
    return inv.reshape(m, 3, 3), ok


@dataclass
class FastFit:
    """Outcome of :func:`fast_lm` and the Schur factors at the returned point.

    q (3n + 3,) full system vector (321-fixed columns as given); T (m, 3); r (m, K)
    residuals (0 where unused); A (m, 3 + p + 1, K) weighted augmented design; Cinv
    (m, 3, 3); X = Cinv [N_ts | b_t] (m, 3, p + 1); Nred (p, p) undamped reduced normal
    matrix; u (m, n, 3) unit vectors station -> target; rho0 (n,) dead paths.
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
    start_ok: bool  # every target block and the reduced matrix were regular at the start
    start_Nred: np.ndarray | None

    @property
    def E(self) -> np.ndarray:
        return self.X[:, :, :-1]


class FastProblem:
    """Structure of one self-calibration problem (relative, optionally absolute slots).

    y (m, K) observations with NaN where absent, w (m, K) weights (0 = unused), n stations,
    cols the estimated columns of q (3n + 3,).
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
        self.cols = np.asarray(cols)
        p = len(self.cols)
        self.p = p
        # full-row buffer: 3 target rows, 3n + 3 rows of q, 1 residual row
        R = 3 + 3 * n + 3 + 1
        self.buf = np.zeros((m, R, K))
        self.sel = np.concatenate([[0, 1, 2], 3 + self.cols, [R - 1]])
        self.ar = np.arange(n)
        self.q_sel = self.cols

    def evaluate(self, q: np.ndarray, T: np.ndarray):
        """Residuals, unit vectors, home unit vectors and dead paths at (q, T)."""
        n = self.n
        S = q[:3 * n].reshape(n, 3)
        H = q[3 * n:]
        dT = T[:, None, :] - S
        d = np.sqrt(np.einsum("mni,mni->mn", dT, dT))
        u = dT / d[..., None]
        d0v = H - S
        rho0 = np.sqrt(np.einsum("ni,ni->n", d0v, d0v))
        u0 = d0v / rho0[:, None]
        if self.absolute:
            comp = np.concatenate([d - rho0, d], axis=1)
        else:
            comp = d - rho0
        r = self.y0 - comp
        return r, u, u0, rho0

    def design(self, r: np.ndarray, u: np.ndarray, u0: np.ndarray) -> np.ndarray:
        """Weighted augmented design A (m, 3 + p + 1, K)."""
        n = self.n
        buf = self.buf
        ut = u.transpose(0, 2, 1)
        buf[:, 0:3, :n] = ut
        Bst = buf[:, 3:3 + 3 * n, :].reshape(self.m, n, 3, self.K)
        ar = self.ar
        Bst[:, ar, :, ar] = (u0 - u).transpose(1, 0, 2)
        buf[:, 3 + 3 * n:6 + 3 * n, :n] = -u0.T
        if self.absolute:
            buf[:, 0:3, n:] = ut
            Bst[:, ar, :, n + ar] = -u.transpose(1, 0, 2)
        buf[:, -1, :] = r
        A = buf[:, self.sel, :]
        A *= self.swT
        return A

    @staticmethod
    def normals(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-target [C | N_ts | b_t] (m, 3, q) and the summed system block (p+1, p+1)."""
        M3 = A[:, :3] @ A.transpose(0, 2, 1)
        As = A[:, 3:]
        S = np.tensordot(As, As, axes=([0, 2], [0, 2]))
        return M3, S

    def reduce(self, M3: np.ndarray, S: np.ndarray, lam: float):
        """Schur complement of the augmented normal matrix with Marquardt damping lam."""
        p = self.p
        C = M3[:, :, :3]
        if lam > 0:
            C = C.copy()
            C.reshape(-1, 9)[:, ::4] *= 1.0 + lam
            S = S.copy()
            S.reshape(-1)[: p * (p + 2): p + 2] *= 1.0 + lam
        Cinv, okb = inv3(C)
        Nts = M3[:, :, 3:]
        X = Cinv @ Nts
        R = S - np.tensordot(Nts, X, axes=([0, 1], [0, 1]))
        return Cinv, X, R, okb


def fast_lm(prob: FastProblem, q0: np.ndarray, T0: np.ndarray, *, max_iterations: int = 100,
            xtol: float = 1e-10, ftol: float = 1e-12) -> FastFit:
    """Levenberg-Marquardt (Gauss-Newton first) from (q0, T0); see the module docstring."""
    p = prob.p
    cols = prob.cols
    q = np.array(q0, dtype=float)
    T = np.array(T0, dtype=float)
    r, u, u0, rho0 = prob.evaluate(q, T)
    rw = r * prob.sw
    cost = float(np.vdot(rw, rw))
    history: list[tuple[int, float, float]] = [(0, cost, float("nan"))]
    A = prob.design(r, u, u0)
    M3, S = prob.normals(A)
    lam = 0.0
    status = 0
    start_ok = True
    start_N = None
    Cinv = X = R = None
    fresh = True  # the factorisation below is the undamped one at the current point
    it = 0
    for it in range(1, max_iterations + 1):
        Cinv, X, R, okb = prob.reduce(M3, S, lam)
        N = R[:p, :p]
        if it == 1:
            start_N = N
            start_ok = bool(okb.all())
        ok = bool(okb.all())
        if ok:
            dth, info = _dposv(N, R[:p, p])[1:]
            ok = info == 0
        if ok:
            dP = X[:, :, p] - X[:, :, :p] @ dth
            step = max(float(np.abs(dth).max()), float(np.abs(dP).max()))
            ok = np.isfinite(step)
        if not ok:
            history.append((it, cost, float("nan")))
            if lam > 1e6:
                status = -1
                break
            lam = max(lam * 10.0, 1e-6)
            fresh = False
            continue
        size = max(float(np.abs(q[cols]).max()), float(np.abs(T).max()))
        tol = xtol * (xtol + size)
        predicted = float(dth @ S[:p, p] + np.vdot(dP, M3[:, :, -1]))
        if step <= tol or predicted <= ftol * cost:
            # at the minimum: the step is at round-off level; keep the current point
            status = 1 if step <= tol else 2
            history.append((it, cost, step))
            fresh = lam == 0
            break
        q_new = q.copy()
        q_new[cols] += dth
        T_new = T + dP
        r2, u2, u02, rho02 = prob.evaluate(q_new, T_new)
        rw2 = r2 * prob.sw
        cost2 = float(np.vdot(rw2, rw2))
        if np.isfinite(cost2) and cost2 <= cost:
            reduction = cost - cost2
            q, T, r, u, u0, rho0, cost = q_new, T_new, r2, u2, u02, rho02, cost2
            A = prob.design(r, u, u0)
            M3, S = prob.normals(A)
            lam = 0.0 if lam < 1e-9 else lam * 0.1
            fresh = True
            history.append((it, cost, step))
            if reduction <= ftol * cost:
                status = 2
                fresh = False
                break
        else:
            history.append((it, cost, step))
            if np.isfinite(cost2) and abs(cost - cost2) <= 1e-12 * abs(cost):
                status = 1  # rejected only at round-off level: at the minimum
                fresh = False
                break
            lam = max(lam * 10.0, 1e-6)
            fresh = False
            if lam > 1e12:
                status = 2
                break
    if not fresh or Cinv is None:
        Cinv, X, R, _okb = prob.reduce(M3, S, 0.0)
    if not prob.all_valid:
        r = np.where(prob.valid, r, 0.0)
    return FastFit(q, T, r, A, Cinv, X, R[:p, :p], u, rho0, cost, status, it, history,
                   start_ok, start_N)
