"""wMPS / iGPS transmitter model: rotating laser fans, forward model and Jacobians.

Conventions (DESIGN.md section 2, the paper's eq. (1)):

* Lengths in mm, angles in rad.
* ``p = R X + T`` maps a global point ``X`` into the transmitter frame (``R``, ``T`` are the
  transmitter's orientation parameters, global -> transmitter). The head rotates about the
  transmitter's own z axis; the head centre in the global frame is ``-R^T T``.
* Plane j of a transmitter at scan angle 0 is ``[a b c] . q + d = 0`` (transmitter frame). At
  scan angle theta the receiver ``p`` lies on the plane when ``[a b c] R_z(theta) p + d = 0``.
* Angle-domain model: with ``u = a x + b y``, ``v = b x - a y``, ``rho = hypot(u, v)``,
  ``phi = atan2(u, v)`` and ``h = c z + d`` (x, y, z of p),
  ``theta_hat = arcsin(-h / rho) - phi`` (principal branch).
* A fan is a *half* plane. ``F(theta) = [a b c] R_z(theta) p + d`` has
  ``dF/dtheta = rho cos(theta + phi) = q . (n x e_z)`` with ``q = R_z(theta) p``; the fan of a
  plane ``(a, b, c, d)`` is, by convention, the half plane where this is positive, i.e. on the
  side of the horizontal in-plane direction ``n x e_z = (b, -a, 0)``. On that half plane the
  principal arcsin branch is the physical crossing. Flipping the sign of all four plane
  parameters selects the other half (the other root ``pi - arcsin(.) - phi``).
* Scan angles are wrapped into [0, 2 pi), angle residuals into (-pi, pi].

Pose perturbation used for Jacobians and covariances: a transmitter's 6 parameters are
``(dx_rot, dy_rot, dz_rot, dTx, dTy, dTz)`` with ``R = Exp([delta]_x) R0`` (rotation vector
``delta`` in rad, applied on the left, i.e. about the transmitter-frame axes through the head)
and ``T = T0 + dT`` (mm, transmitter frame).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from metrology.errors import DataError

TWO_PI = 2.0 * np.pi

__all__ = [
    "Transmitter",
    "fan_plane",
    "forward",
    "rotation_from_angles",
    "rotation_from_vector",
    "rotation_to_angles",
    "rotation_to_vector",
    "wrap_2pi",
    "wrap_pi",
]


# --------------------------------------------------------------------------------------------
# angle helpers
# --------------------------------------------------------------------------------------------
def wrap_2pi(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles (rad) into [0, 2 pi). NaN stays NaN."""
    out = np.mod(np.asarray(a, dtype=float), TWO_PI)
    return np.where(out >= TWO_PI, out - TWO_PI, out)


def wrap_pi(a: np.ndarray | float) -> np.ndarray:
    """Wrap angle differences (rad) into (-pi, pi]. NaN stays NaN."""
    a = np.asarray(a, dtype=float)
    r = a - TWO_PI * np.rint(a * (1.0 / TWO_PI))
    return np.where(r <= -np.pi, r + TWO_PI, r)


# --------------------------------------------------------------------------------------------
# rotations
# --------------------------------------------------------------------------------------------
def rotation_from_vector(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix (3,3) (or (n,3,3)) from a rotation vector (rad), Rodrigues' formula."""
    return np.asarray(Rotation.from_rotvec(np.asarray(rotvec, float)).as_matrix())


def rotation_to_vector(R: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a rotation matrix (3,3) or a stack (n,3,3)."""
    return np.asarray(Rotation.from_matrix(np.asarray(R, float)).as_rotvec())


def rotation_from_angles(rx: float, ry: float, rz: float) -> np.ndarray:
    """``R = R_z(rz) R_y(ry) R_x(rx)`` (rad; extrinsic x, then y, then z)."""
    return np.asarray(Rotation.from_euler("xyz", [rx, ry, rz]).as_matrix())


def rotation_to_angles(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_from_angles`: ``(rx, ry, rz)`` in rad."""
    return np.asarray(Rotation.from_matrix(np.asarray(R, float)).as_euler("xyz"))


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """Vectorised Rodrigues: (..., 3) rotation vectors -> (..., 3, 3) matrices."""
    w = np.asarray(w, float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros((*w.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    A = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    B = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + A * K + B * (K @ K)


# --------------------------------------------------------------------------------------------
# transmitter
# --------------------------------------------------------------------------------------------
def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Transmitter:
    """One rotating-head transmitter.

    planes: (2, 4) plane parameters ``(a, b, c, d)`` of the two fans at scan angle 0, in the
        transmitter frame (d in mm). The sign selects the fan's half plane (module docstring).
    R: (3, 3) rotation global -> transmitter. T: (3,) translation in mm, ``p = R X + T``.
    """

    planes: np.ndarray
    R: np.ndarray
    T: np.ndarray

    def __post_init__(self) -> None:
        P = np.asarray(self.planes, float)
        R = np.asarray(self.R, float)
        T = np.asarray(self.T, float).reshape(-1)
        if P.shape != (2, 4):
            raise DataError(f"planes must have shape (2, 4), got {P.shape}", field="planes")
        if R.shape != (3, 3):
            raise DataError(f"R must have shape (3, 3), got {R.shape}", field="R")
        if T.shape != (3,):
            raise DataError(f"T must have shape (3,), got {T.shape}", field="T")
        for name, arr in (("planes", P), ("R", R), ("T", T)):
            if not np.all(np.isfinite(arr)):
                raise DataError(f"{name} contains non-finite values", field=name)
        if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-9 or np.linalg.det(R) <= 0:
            raise DataError("R is not a proper rotation matrix (R^T R != I or det <= 0)",
                            field="R")
        if np.any(np.hypot(P[:, 0], P[:, 1]) <= 1e-12 * np.linalg.norm(P[:, :3], axis=1)):
            raise DataError("a fan plane with a = b = 0 is perpendicular to the rotation axis "
                            "and never sweeps a receiver", field="planes")
        object.__setattr__(self, "planes", _readonly(P))
        object.__setattr__(self, "R", _readonly(R))
        object.__setattr__(self, "T", _readonly(T))

    # -- constructors ---------------------------------------------------------------------
    @classmethod
    def from_centre(cls, planes: np.ndarray, R: np.ndarray, centre: np.ndarray) -> Transmitter:
        """Build from the head centre in the global frame (mm): ``T = -R centre``."""
        R = np.asarray(R, float)
        return cls(planes, R, -R @ np.asarray(centre, float))

    @classmethod
    def from_pose(cls, planes: np.ndarray, rotvec: np.ndarray, T: np.ndarray) -> Transmitter:
        """Build from a rotation vector (rad) and translation (mm)."""
        return cls(planes, rotation_from_vector(rotvec), T)

    # -- derived --------------------------------------------------------------------------
    @property
    def centre(self) -> np.ndarray:
        """Head centre in the global frame (mm), ``-R^T T``."""
        return -self.R.T @ self.T

    @property
    def rotvec(self) -> np.ndarray:
        """Rotation vector (rad) of R."""
        return rotation_to_vector(self.R)

    def perturbed(self, delta: np.ndarray) -> Transmitter:
        """Pose after the 6-parameter update ``(delta_rot (rad), dT (mm))`` (left rotation)."""
        delta = np.asarray(delta, float)
        return Transmitter(self.planes, _exp_so3(delta[:3]) @ self.R, self.T + delta[3:])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Transmitter):
            return NotImplemented
        return (np.array_equal(self.planes, other.planes) and np.array_equal(self.R, other.R)
                and np.array_equal(self.T, other.T))

    __hash__ = object.__hash__

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (exact float round trip through :meth:`from_dict`)."""
        return {"planes": self.planes.tolist(), "R": self.R.tolist(), "T": self.T.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Transmitter:
        try:
            return cls(np.array(d["planes"], float), np.array(d["R"], float),
                       np.array(d["T"], float))
        except KeyError as exc:
            raise DataError(f"transmitter dict misses key {exc}", field=str(exc)) from exc


def fan_plane(tilt: float, azimuth: float = 0.0, offset: float = 0.0) -> np.ndarray:
    """Plane parameters (4,) of an iGPS-like fan at scan angle 0 (transmitter frame).

    The fan is the vertical half plane through the rotation axis that points to ``azimuth``
    (rad, from +x towards +y), rotated by ``tilt`` (rad, e.g. +-30 deg) about that horizontal
    direction; ``offset`` (mm) shifts it along its normal (d = -offset). The sign is chosen so
    that the fan covers the half plane in direction ``azimuth`` (principal arcsin branch).
    """
    ca, sa = np.cos(azimuth), np.sin(azimuth)
    n = np.array([-sa * np.cos(tilt), ca * np.cos(tilt), np.sin(tilt)])
    return np.array([n[0], n[1], n[2], -offset])


# --------------------------------------------------------------------------------------------
# stacked model evaluation
# --------------------------------------------------------------------------------------------
def stack_transmitters(transmitters: Sequence[Transmitter]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(planes (t,2,4), R (t,3,3), T (t,3)) of a sequence of transmitters."""
    if len(transmitters) == 0:
        raise DataError("at least one transmitter is required", field="transmitters")
    for i, tr in enumerate(transmitters):
        if not isinstance(tr, Transmitter):
            raise DataError(f"transmitters[{i}] is not a Transmitter", field="transmitters")
    P = np.stack([tr.planes for tr in transmitters])
    R = np.stack([tr.R for tr in transmitters])
    T = np.stack([tr.T for tr in transmitters])
    return P, R, T


def affine_maps(P: np.ndarray, R: np.ndarray, T: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-plane affine maps of global X: ``u = X Au + bu``, ``v = X Av + bv``, ``h = X Ah + bh``.

    Planes are flattened to m = 2 t columns (column ``2 i + j`` = transmitter i, plane j);
    ``Au`` etc. are (3, m), ``bu`` etc. (m,). u = a x + b y, v = b x - a y, h = c z + d with
    (x, y, z) = p = R X + T.
    """
    a, b, c, d = (P[:, :, i] for i in range(4))  # (t, 2)
    r0, r1, r2 = R[:, 0, :], R[:, 1, :], R[:, 2, :]  # rows (t, 3)
    Au = a[..., None] * r0[:, None] + b[..., None] * r1[:, None]  # (t, 2, 3)
    Av = b[..., None] * r0[:, None] - a[..., None] * r1[:, None]
    Ah = np.broadcast_to(c[..., None] * r2[:, None], Au.shape)
    bu = a * T[:, 0, None] + b * T[:, 1, None]
    bv = b * T[:, 0, None] - a * T[:, 1, None]
    bh = c * T[:, 2, None] + d
    return (Au.reshape(-1, 3).T.copy(), Av.reshape(-1, 3).T.copy(), Ah.reshape(-1, 3).T.copy(),
            bu.reshape(-1), bv.reshape(-1), bh.reshape(-1))


@dataclass
class ModelEval:
    """Model quantities at k points for the m = 2 t planes; arrays (k, m), plane 2 i + j.

    theta: predicted scan angle (rad, unwrapped principal branch), s = -h / rho (the arcsin
    argument), D = dF/dtheta = sqrt(rho^2 - h^2) (the lever arm, mm times |n|),
    reach: |s| <= 1 (the plane reaches the point), u, v, h, rho as in the module docstring,
    X: (k, 3) the global points (mm).
    """

    theta: np.ndarray
    s: np.ndarray
    D: np.ndarray
    reach: np.ndarray
    u: np.ndarray
    v: np.ndarray
    h: np.ndarray
    rho: np.ndarray
    X: np.ndarray

    FIELDS = ("theta", "s", "D", "reach", "u", "v", "h", "rho", "X")

    def take(self, sel: np.ndarray) -> ModelEval:
        """Subset of points (boolean mask or index array)."""
        return ModelEval(*(getattr(self, f)[sel] for f in self.FIELDS))

    def put(self, sel: np.ndarray, other: ModelEval) -> None:
        """Overwrite the points ``sel`` with ``other`` (in place)."""
        for f in self.FIELDS:
            getattr(self, f)[sel] = getattr(other, f)

    def _safe_D(self) -> np.ndarray:
        floor = 1e-12 * self.rho + 1e-300
        return np.where(self.D > floor, self.D, floor)

    def jac_X_components(self, maps: tuple[np.ndarray, ...]
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """d theta / d X as three (k, m) arrays (x, y, z components), rad/mm, global frame.

        ``theta = arcsin(-h/rho) - atan2(u, v)`` gives
        ``d theta = alpha du + beta dv - dh / D`` with
        ``alpha = (h u / D - v) / rho^2`` and ``beta = (h v / D + u) / rho^2``.
        """
        Au, Av, Ah = maps[0], maps[1], maps[2]
        D = self._safe_D()
        irho2 = 1.0 / np.where(self.rho > 0, self.rho * self.rho, 1.0)
        hD = self.h / D
        alpha = (hD * self.u - self.v) * irho2
        beta = (hD * self.v + self.u) * irho2
        gamma = -1.0 / D
        return tuple(alpha * Au[n] + beta * Av[n] + gamma * Ah[n] for n in range(3))  # type: ignore[return-value]

    def jac_X(self, maps: tuple[np.ndarray, ...]) -> np.ndarray:
        """d theta / d X (k, m, 3) in rad/mm (global frame)."""
        return np.stack(self.jac_X_components(maps), axis=-1)

    def jac_pose(self, P: np.ndarray, R: np.ndarray) -> np.ndarray:
        """d theta / d (delta_rot, dT) of each plane's own transmitter, (k, m, 6).

        ``d theta = -(g . dp) / D`` with g the plane normal at the predicted angle
        (transmitter frame) and ``dp = delta x (R X) + dT``.
        """
        k = self.X.shape[0]
        D = self._safe_D()
        irho2 = 1.0 / np.where(self.rho > 0, self.rho * self.rho, 1.0)
        Dr = np.where(self.reach, self.D, 0.0)
        ct = (Dr * self.v - self.h * self.u) * irho2
        st = (-self.h * self.v - Dr * self.u) * irho2
        a, b, c = (np.repeat(P[:, :, i].reshape(-1)[None], k, 0) for i in range(3))
        g = np.stack([a * ct + b * st, b * ct - a * st, c], axis=-1) / D[..., None]
        X = self.X
        y = (X[:, None, None, 0] * R[None, :, :, 0] + X[:, None, None, 1] * R[None, :, :, 1]
             + X[:, None, None, 2] * R[None, :, :, 2])  # R X, (k, t, 3)
        y = np.repeat(y, 2, axis=1)  # (k, m, 3)
        return np.concatenate([np.cross(g, y), -g], axis=-1)


def evaluate(P: np.ndarray, R: np.ndarray, T: np.ndarray, X: np.ndarray,
             maps: tuple[np.ndarray, ...] | None = None) -> ModelEval:
    """Evaluate the angle-domain model of stacked transmitters at global points X (k,3) mm."""
    if maps is None:
        maps = affine_maps(P, R, T)
    Au, Av, Ah, bu, bv, bh = maps
    X = np.asarray(X, float)
    x0, x1, x2 = X[:, 0, None], X[:, 1, None], X[:, 2, None]
    # elementwise rather than X @ Au: a K=3 matmul gains nothing from (threaded) BLAS
    u = x0 * Au[0] + x1 * Au[1] + x2 * Au[2] + bu
    v = x0 * Av[0] + x1 * Av[1] + x2 * Av[2] + bv
    h = x0 * Ah[0] + x1 * Ah[1] + x2 * Ah[2] + bh
    rho2 = u * u + v * v
    rho = np.sqrt(rho2)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -h / rho
    reach = (np.abs(s) <= 1.0) & (rho > 0)
    sc = np.clip(np.where(np.isnan(s), 0.0, s), -1.0, 1.0)
    theta = np.arcsin(sc) - np.arctan2(u, v)
    D = np.sqrt(np.maximum(rho2 - h * h, 0.0))
    return ModelEval(theta=theta, s=s, D=D, reach=reach, u=u, v=v, h=h, rho=rho, X=X)


def forward(transmitters: Sequence[Transmitter], X: np.ndarray, *,
            elevation_limit: float | None = None, max_range: float | None = None,
            min_range: float | None = None) -> np.ndarray:
    """Scan angles (k, t, 2) in [0, 2 pi) rad of global points X (k, 3) mm.

    The principal arcsin branch is the fan's half plane (see module docstring), so every
    receiver that a fan reaches is crossed exactly once per turn. NaN where the plane never
    reaches the receiver (|arcsin argument| > 1, e.g. straight above a tilted fan), where the
    receiver's elevation ``atan2(z, hypot(x, y))`` in the transmitter frame exceeds
    ``elevation_limit`` (rad, the fan's vertical opening), or its distance to the head is
    outside [``min_range``, ``max_range``] (mm).
    """
    X = np.atleast_2d(np.asarray(X, float))
    if X.ndim != 2 or X.shape[1] != 3:
        raise DataError(f"X must have shape (k, 3), got {X.shape}", field="X")
    if not np.all(np.isfinite(X)):
        raise DataError("X contains non-finite values", field="X")
    P, R, T = stack_transmitters(transmitters)
    t = P.shape[0]
    ev = evaluate(P, R, T, X)
    theta = wrap_2pi(ev.theta).reshape(-1, t, 2)
    seen = ev.reach.reshape(-1, t, 2).copy()
    if elevation_limit is not None or max_range is not None or min_range is not None:
        p = np.einsum("tij,kj->kti", R, X) + T[None]
        rng = np.linalg.norm(p, axis=-1)
        ok = np.ones(rng.shape, bool)
        if elevation_limit is not None:
            ok &= np.abs(np.arctan2(p[..., 2], np.hypot(p[..., 0], p[..., 1]))) \
                <= elevation_limit
        if max_range is not None:
            ok &= rng <= max_range
        if min_range is not None:
            ok &= rng >= min_range
        seen &= ok[..., None]
    return np.where(seen, theta, np.nan)
