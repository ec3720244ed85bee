"""Observation model, datum parameterisation and start values for multilateration.

Conventions (project-wide, lengths in mm): station i (1-based in names, column i-1 in
arrays) at B_i, home point P_0, targets P_1..P_m (row j-1).  A relative interferometer
length is l_ij = |P_j - B_i| - |P_0 - B_i|; an absolute (ADM) distance is |P_j - B_i|.

The *full* system vector is q = [B_1, ..., B_n, P_0] (3n + 3,).  A datum selects the
estimated columns of q:

* "321": B_1 = 0, y_2 = z_2 = 0, z_3 = 0 -> parameters x2, x3, y3, x4, y4, z4, ...,
  x0, y0, z0 (3n - 3; Table 1 of the paper for n = 4);
* "free": all 3n + 3 columns, with 6 inner constraints on the stations.

Observation slots per target: K = n (relative only) or 2n (relative then absolute).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import lapack

from metrology.errors import GeometryError

_dgesdd = lapack.dgesdd


# --------------------------------------------------------------------------- parameters
def free_columns(n: int, datum: str) -> np.ndarray:
    """Indices into q (3n + 3,) of the estimated parameters for ``datum``."""
    if datum == "free":
        return np.arange(3 * n + 3)
    fixed = {0, 1, 2, 4, 5, 8}  # x1 y1 z1, y2 z2, z3
    return np.array([k for k in range(3 * n + 3) if k not in fixed])


def parameter_names(n: int, datum: str) -> list[str]:
    """Names of the estimated parameters, e.g. ['x2', 'x3', 'y3', ..., 'x0', 'y0', 'z0']."""
    names = []
    for k in free_columns(n, datum):
        i, c = divmod(int(k), 3)
        names.append("xyz"[c] + str(0 if i == n else i + 1))
    return names


def columns_from_names(names: list[str], n: int) -> np.ndarray:
    """Inverse of :func:`parameter_names`: q column of each name (x0 = home x)."""
    cols = []
    for nm in names:
        c = "xyz".index(nm[0])
        i = int(nm[1:])
        cols.append(3 * (n if i == 0 else i - 1) + c)
    return np.array(cols, dtype=int)


def pack(stations: np.ndarray, home: np.ndarray) -> np.ndarray:
    """q = [B_1..B_n, P_0] (..., 3n + 3) from stations (..., n, 3) and home (..., 3)."""
    S = np.asarray(stations, float)
    return np.concatenate([S.reshape(*S.shape[:-2], -1), np.asarray(home, float)], axis=-1)


def unpack(q: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pack`: (stations (..., n, 3), home (..., 3))."""
    return q[..., : 3 * n].reshape(*q.shape[:-1], n, 3), q[..., 3 * n:]


# --------------------------------------------------------------------------- model
def predict(stations: np.ndarray, home: np.ndarray, targets: np.ndarray, absolute: bool
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Computed observations and Jacobians, batched over leading axes.

    stations (..., n, 3), home (..., 3), targets (..., m, 3) in mm.
    Returns computed (..., m, K), Jt (..., m, K, 3) = d computed / d P_j (unit vectors),
    Jq (..., m, K, n + 1, 3) = d computed / d [B_1..B_n, P_0] (station blocks and home).
    """
    n = stations.shape[-2]
    dT = targets[..., :, None, :] - stations[..., None, :, :]  # (..., m, n, 3)
    d = np.sqrt(np.einsum("...i,...i->...", dT, dT))
    u = dT / d[..., None]
    d0v = home[..., None, :] - stations  # (..., n, 3)
    rho0 = np.sqrt(np.einsum("...i,...i->...", d0v, d0v))
    u0 = d0v / rho0[..., None]
    rel = d - rho0[..., None, :]
    K = 2 * n if absolute else n
    batch_m = targets.shape[:-1]
    Jq = np.zeros((*batch_m, K, n + 1, 3))
    ar = np.arange(n)
    Jq[..., ar, ar, :] = u0[..., None, :, :] - u
    Jq[..., :n, n, :] = -np.broadcast_to(u0[..., None, :, :], u.shape)
    if absolute:
        Jq[..., n + ar, ar, :] = -u
        return (np.concatenate([rel, d], axis=-1), np.concatenate([u, u], axis=-2), Jq)
    return rel, u, Jq


class Model:
    """Residual function for :func:`metrology.adjustment.schur.schur_lm`.

    ``y`` (m, K) observations (NaN where absent), ``q_fixed`` (..., 3n + 3) values of the
    non-estimated columns, ``cols`` the estimated columns of q (theta = q[cols]).
    """

    def __init__(self, y: np.ndarray, n: int, absolute: bool, q_fixed: np.ndarray,
                 cols: np.ndarray):
        self.valid = np.isfinite(y)
        self.y = np.where(self.valid, y, 0.0)
        self.n = n
        self.absolute = absolute
        self.q_fixed = np.asarray(q_fixed, float)
        self.cols = np.asarray(cols)

    def q(self, theta: np.ndarray) -> np.ndarray:
        if theta.ndim == 1 and self.q_fixed.ndim == 1:
            q = self.q_fixed.copy()
            q[self.cols] = theta
            return q
        q = np.array(np.broadcast_to(self.q_fixed, (*theta.shape[:-1], self.q_fixed.shape[-1])))
        q[..., self.cols] = theta
        return q

    def subset(self, index: np.ndarray) -> Model:
        """The model of batch members ``index`` (leading axis of y / q_fixed if batched)."""
        y = np.where(self.valid, self.y, np.nan)
        y = y[index] if y.ndim == 3 else y
        qf = self.q_fixed[index] if self.q_fixed.ndim == 2 else self.q_fixed
        return Model(y, self.n, self.absolute, qf, self.cols)

    def __call__(self, theta: np.ndarray, targets: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        S, H = unpack(self.q(theta), self.n)
        c, Jt, Jq = predict(S, H, targets, self.absolute)
        r = np.where(self.valid, self.y - c, 0.0)
        Js = Jq.reshape(*Jq.shape[:-2], -1)[..., self.cols]
        return r, Jt, Js


# --------------------------------------------------------------------------- frames
def frame_321(stations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and translation t with B' = R (B - t) in the 321 frame.

    B_1 -> origin, B_2 on +x, B_3 in the xy plane with y_3 > 0 (proper rotation, so the
    handedness of the input layout is kept).
    """
    B = np.asarray(stations, float)
    # 3-vectors: plain float arithmetic (numpy's per-call cost dominates at this size)
    (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = B[:3].tolist()
    ax, ay, az = x1 - x0, y1 - y0, z1 - z0
    L = math.sqrt(ax * ax + ay * ay + az * az)
    if not L > 0:
        raise GeometryError("stations 1 and 2 coincide: the 321 datum is undefined",
                            field="nominal", reason="degenerate_datum")
    ax, ay, az = ax / L, ay / L, az / L
    vx, vy, vz = x2 - x0, y2 - y0, z2 - z0
    dot = vx * ax + vy * ay + vz * az
    vx, vy, vz = vx - dot * ax, vy - dot * ay, vz - dot * az
    h = math.sqrt(vx * vx + vy * vy + vz * vz)
    if h <= 1e-9 * max(L, 1.0):
        raise GeometryError(
            f"stations 1, 2, 3 are collinear (station 3 is {h:.3g} mm off the line 1-2): "
            "the 321 datum is undefined", field="nominal", reason="degenerate_datum")
    bx, by, bz = vx / h, vy / h, vz / h
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    return np.array([[ax, ay, az], [bx, by, bz], [cx, cy, cz]]), B[0].copy()


def out_of_plane_spread(stations: np.ndarray) -> tuple[float, float]:
    """(max distance of a station from the best-fit plane, extent of the layout), mm."""
    B = np.asarray(stations, float)
    c = B - B.mean(axis=0)
    if len(B) >= 3:
        # LAPACK directly (numpy's wrapper costs more than the 3-column SVD itself)
        _u, _s, vt, info = _dgesdd(c, compute_uv=1, full_matrices=0)
        if info != 0:
            _u, _s, vt = np.linalg.svd(c, full_matrices=False)
    else:
        _u, _s, vt = np.linalg.svd(c, full_matrices=False)
    dist = np.abs(c @ vt[-1])
    extent = float(np.sqrt(np.einsum("ni,ni->n", c, c).max())) if len(B) else 0.0
    return float(dist.max()), extent


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation R and translation t with dst ~ R src + t (Kabsch), batched.

    src, dst (..., n, 3). Proper rotations only (det R = +1).
    """
    cs = src.mean(axis=-2, keepdims=True)
    cd = dst.mean(axis=-2, keepdims=True)
    H = np.swapaxes(src - cs, -1, -2) @ (dst - cd)
    U, _s, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1
    D[..., 1, 1] = 1
    D[..., 2, 2] = d
    R = np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
    t = cd[..., 0, :] - (R @ cs[..., 0, :, None])[..., 0]
    return R, t


def inner_constraints(stations: np.ndarray) -> np.ndarray:
    """G (3n + 3, 6): translations and rotations of the stations (home rows zero).

    Used as G^T dq = 0 (minimum trace over the station coordinates); rotations about
    the station centroid.
    """
    B = np.asarray(stations, float)
    n = len(B)
    c = B - B.mean(axis=0)
    G = np.zeros((3 * n + 3, 6))
    for k in range(3):
        G[k:3 * n:3, k] = 1.0
    x, y, z = c[:, 0], c[:, 1], c[:, 2]
    # rotation about x: (0, -z, y); about y: (z, 0, -x); about z: (-y, x, 0)
    G[1:3 * n:3, 3], G[2:3 * n:3, 3] = -z, y
    G[0:3 * n:3, 4], G[2:3 * n:3, 4] = z, -x
    G[0:3 * n:3, 5], G[1:3 * n:3, 5] = -y, x
    return G


# --------------------------------------------------------------------------- start values
def linear_trilateration(stations: np.ndarray, ranges: np.ndarray, fallback: np.ndarray
                         ) -> np.ndarray:
    """Closed-form point from >= 4 ranges, batched: rows [-2 B_i, 1] [x; |x|^2] = r^2 - |B|^2.

    stations (..., n, 3); ranges (..., k, n) mm with NaN for missing; fallback
    broadcastable to (..., k, 3) (e.g. ``home[..., None, :]``), used where there are fewer
    than 4 ranges or the system is singular.  Exact ranges give the exact point.
    Returns (..., k, 3).
    """
    B = np.asarray(stations, float)
    R = np.asarray(ranges, float)
    ok = np.isfinite(R)
    # centre the problem on the station centroid for conditioning
    c = B.mean(axis=-2)
    Bc = B - c[..., None, :]
    Bck = np.broadcast_to(Bc[..., None, :, :], (*R.shape, 3))
    A = np.concatenate([-2.0 * Bck, np.ones((*R.shape, 1))], axis=-1)
    rhs = np.where(ok, R, 0.0) ** 2 - np.einsum("...i,...i->...", Bck, Bck)
    A = A * ok[..., None]
    rhs = rhs * ok
    N = np.swapaxes(A, -1, -2) @ A
    b = (np.swapaxes(A, -1, -2) @ rhs[..., None])[..., 0]
    enough = ok.sum(axis=-1) >= 4
    scale = np.trace(N, axis1=-2, axis2=-1)[..., None, None] + 1e-300
    Ns = np.where(enough[..., None, None], N, np.eye(4)) / np.where(
        enough[..., None, None], scale, 1.0)
    det = np.linalg.det(Ns)
    good = enough & (np.abs(det) > 1e-14)
    Ns = np.where(good[..., None, None], Ns, np.eye(4))
    sol = np.linalg.solve(Ns, (b / np.where(enough[..., None], scale[..., 0], 1.0))[..., None])
    x = sol[..., :3, 0] + c[..., None, :]
    return np.where(good[..., None], x, np.broadcast_to(np.asarray(fallback, float), x.shape))
