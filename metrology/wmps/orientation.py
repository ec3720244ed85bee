"""Orientation calibration of a wMPS network: bundle adjustment of every transmitter pose.

Unknowns: 6 pose parameters per transmitter (left rotation vector and translation, see
:mod:`metrology.wmps.model`) and the 3 coordinates (global, mm) of every receiver position.
Observations (all weighted by their a-priori sigma):

* scan angles theta (rad) of every receiver, transmitter and plane (NaN = not seen);
* control points: a receiver whose global coordinates were measured independently (e.g. by a
  laser tracker) -- each coordinate is a pseudo-observation with its own sigma (mm);
* scale bars: two receivers (at unknown positions) whose distance is known (mm, sigma).

Datum: with >= 3 non-collinear control points, the control points define the frame (and the
scale); nothing is fixed. Without control points, one transmitter (default the first) is fixed
at its given pose and the scale comes from the scale bars -- angles alone carry no scale.

The receiver blocks (3x3, or 3s x 3s for receivers joined by scale bars) are eliminated by a
Schur complement; the reduced (6t x 6t) system is solved with Levenberg-Marquardt damping.
Quality: a-posteriori variance factor, chi-square global test, redundancy numbers, Baarda's
standardised residuals and iterative data snooping (largest |w| above the critical value is
rejected and the adjustment repeated).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from metrology._json import jsonable
from metrology.adjustment.statistics import (
    GlobalTest,
    baarda_critical,
    global_test,
    redundancy_numbers,
    standardised_residuals,
)
from metrology.errors import ConvergenceError, DataError, GeometryError
from metrology.wmps.calibration import WmpsCalibration, pose_parameter_names
from metrology.wmps.model import (
    Transmitter,
    _exp_so3,
    affine_maps,
    evaluate,
    stack_transmitters,
    wrap_2pi,
    wrap_pi,
)

__all__ = ["ControlPoints", "OrientationResult", "ScaleBars", "calibrate_orientation"]

Datum = Literal["auto", "control_points", "fixed_transmitter"]


@dataclass(frozen=True, eq=False)
class ControlPoints:
    """Receivers at independently measured points.

    receiver: (c,) row indices into the theta array. xyz: (c, 3) global coordinates (mm).
    sigma: standard deviation of each coordinate (mm): scalar, (c,) or (c, 3).
    """

    receiver: np.ndarray
    xyz: np.ndarray
    sigma: Any

    def __post_init__(self) -> None:
        idx = np.asarray(self.receiver).reshape(-1)
        xyz = np.asarray(self.xyz, float)
        if not np.issubdtype(idx.dtype, np.integer):
            raise DataError("control receiver indices must be integers", field="control.receiver")
        if xyz.shape != (idx.size, 3):
            raise DataError(f"control xyz must have shape ({idx.size}, 3), got {xyz.shape}",
                            field="control.xyz")
        if not np.all(np.isfinite(xyz)):
            raise DataError("control xyz contains non-finite values", field="control.xyz")
        if np.unique(idx).size != idx.size:
            raise DataError("a receiver is listed twice as a control point",
                            field="control.receiver")
        sig = np.asarray(self.sigma, float)
        if sig.ndim == 1:
            sig = sig[:, None]
        try:
            sig = np.broadcast_to(sig, (idx.size, 3)).copy()
        except ValueError as exc:
            raise DataError("control sigma must be a scalar, (c,) or (c, 3)",
                            field="control.sigma") from exc
        if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise DataError("control sigma must be finite and > 0 (mm)", field="control.sigma")
        object.__setattr__(self, "receiver", idx.astype(int))
        object.__setattr__(self, "xyz", xyz)
        object.__setattr__(self, "sigma", sig)


@dataclass(frozen=True, eq=False)
class ScaleBars:
    """Scale-bar observations: |X[first] - X[second]| = length (mm) +- sigma (mm)."""

    first: np.ndarray
    second: np.ndarray
    length: np.ndarray
    sigma: Any

    def __post_init__(self) -> None:
        a = np.asarray(self.first).reshape(-1)
        b = np.asarray(self.second).reshape(-1)
        L = np.asarray(self.length, float).reshape(-1)
        if not (np.issubdtype(a.dtype, np.integer) and np.issubdtype(b.dtype, np.integer)):
            raise DataError("scale-bar receiver indices must be integers", field="scale_bars")
        if not (a.size == b.size == L.size):
            raise DataError("scale bars: first, second and length must have equal lengths",
                            field="scale_bars")
        if np.any(a == b):
            raise DataError("a scale bar joins a receiver to itself", field="scale_bars")
        if not np.all(np.isfinite(L)) or np.any(L <= 0):
            raise DataError("scale-bar lengths must be finite and > 0 (mm)",
                            field="scale_bars.length")
        sig = np.broadcast_to(np.asarray(self.sigma, float), L.shape).copy()
        if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise DataError("scale-bar sigma must be finite and > 0 (mm)",
                            field="scale_bars.sigma")
        object.__setattr__(self, "first", a.astype(int))
        object.__setattr__(self, "second", b.astype(int))
        object.__setattr__(self, "length", L)
        object.__setattr__(self, "sigma", sig)


@dataclass(frozen=True, eq=False)
class OrientationResult:
    """Result of :func:`calibrate_orientation`.

    Residuals are observed - computed: angles in rad (n, t, 2), control coordinates in mm
    (c, 3), scale bars in mm (b,). ``*_w`` are Baarda's standardised residuals and
    ``*_redundancy`` the redundancy numbers (NaN where the observation is unused/rejected).
    """

    calibration: WmpsCalibration
    receiver_positions: np.ndarray
    receiver_covariance: np.ndarray
    angle_residuals: np.ndarray
    angle_w: np.ndarray
    angle_redundancy: np.ndarray
    control_residuals: np.ndarray
    control_w: np.ndarray
    control_redundancy: np.ndarray
    scale_residuals: np.ndarray
    scale_w: np.ndarray
    scale_redundancy: np.ndarray
    global_test: GlobalTest
    variance_factor: float
    dof: int
    n_observations: int
    n_unknowns: int
    rejected: tuple[dict[str, Any], ...]
    iterations: int
    converged: bool
    termination: str
    datum: str
    datum_type: str
    alpha: float
    critical_value: float
    history: tuple[float, ...] = field(default=())

    def to_dict(self) -> dict[str, Any]:
        return jsonable({
            "kind": "wmps_orientation_calibration_result",
            "units": {"length": "mm", "angle": "rad"},
            "calibration": self.calibration.to_dict(),
            "parameter_sigmas": self.calibration.sigmas,
            "receiver_positions": self.receiver_positions,
            "receiver_covariance": self.receiver_covariance,
            "residuals": {
                "angle": self.angle_residuals, "angle_w": self.angle_w,
                "angle_redundancy": self.angle_redundancy,
                "control": self.control_residuals, "control_w": self.control_w,
                "control_redundancy": self.control_redundancy,
                "scale_bar": self.scale_residuals, "scale_bar_w": self.scale_w,
                "scale_bar_redundancy": self.scale_redundancy,
            },
            "global_test": self.global_test.to_dict(),
            "variance_factor": self.variance_factor,
            "dof": self.dof,
            "n_observations": self.n_observations,
            "n_unknowns": self.n_unknowns,
            "data_snooping": {"alpha": self.alpha, "critical_value": self.critical_value,
                              "rejected": list(self.rejected)},
            "iterations": self.iterations,
            "converged": self.converged,
            "termination": self.termination,
            "cost_history": list(self.history),
            "datum": self.datum,
            "datum_type": self.datum_type,
        })


# --------------------------------------------------------------------------------------------
class _Problem:
    """Observation bookkeeping and normal-equation assembly for the bundle adjustment."""

    def __init__(self, P: np.ndarray, theta: np.ndarray, sig_ang: np.ndarray,
                 control: ControlPoints | None, bars: ScaleBars | None, free: np.ndarray):
        self.P = P
        self.n, self.m = theta.shape
        self.t = self.m // 2
        self.th = np.where(np.isfinite(theta), wrap_2pi(np.nan_to_num(theta)), 0.0)
        self.use_a = np.isfinite(theta)
        self.sig_a = sig_ang
        self.ci = control.receiver if control is not None else np.zeros(0, int)
        self.cxyz = control.xyz if control is not None else np.zeros((0, 3))
        self.csig = control.sigma if control is not None else np.zeros((0, 3))
        self.use_c = np.ones(self.cxyz.shape, bool)
        if bars is not None:
            self.ba, self.bb, self.bL, self.bsig = bars.first, bars.second, bars.length, bars.sigma
        else:
            self.ba = self.bb = np.zeros(0, int)
            self.bL = self.bsig = np.zeros(0)
        self.use_b = np.ones(self.bL.shape, bool)
        self.free = free  # (t,) bool
        self._groups()

    # receivers joined by scale bars form one elimination block
    def _groups(self) -> None:
        parent = np.arange(self.n)

        def find(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = int(parent[i])
            return i

        for a, b in zip(self.ba.tolist(), self.bb.tolist(), strict=True):
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
        root = np.array([find(i) for i in range(self.n)])
        _, label = np.unique(root, return_inverse=True)
        members: dict[int, list[int]] = {}
        for i, g in enumerate(label.tolist()):
            members.setdefault(g, []).append(i)
        self.classes: dict[int, np.ndarray] = {}
        by_size: dict[int, list[list[int]]] = {}
        for mem in members.values():
            by_size.setdefault(len(mem), []).append(mem)
        self.loc_class = np.zeros(self.n, int)  # size class of each receiver
        self.loc_group = np.zeros(self.n, int)  # group index within its class
        self.loc_slot = np.zeros(self.n, int)  # slot within its group
        for s, groups in by_size.items():
            G = np.array(groups, int)
            self.classes[s] = G
            for gi, mem in enumerate(groups):
                for sl, r in enumerate(mem):
                    self.loc_class[r], self.loc_group[r], self.loc_slot[r] = s, gi, sl
        if self.n > 0 and max(by_size) > 64:
            raise DataError(f"{max(by_size)} receivers are chained together by scale bars; "
                            f"use separate receivers for separate bar placements",
                            field="scale_bars")

    def n_obs(self) -> int:
        return int(self.use_a.sum() + self.use_c.sum() + self.use_b.sum())

    def n_unknowns(self) -> int:
        return int(6 * self.free.sum() + 3 * self.n)

    def residuals(self, R: np.ndarray, T: np.ndarray, X: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        ev = evaluate(self.P, R, T, X)
        ra = np.where(self.use_a, wrap_pi(self.th - ev.theta), 0.0)
        rc = np.where(self.use_c, self.cxyz - X[self.ci], 0.0)
        dist = np.linalg.norm(X[self.ba] - X[self.bb], axis=1)
        rb = np.where(self.use_b, self.bL - dist, 0.0)
        cost = float(np.sum((ra / self.sig_a) ** 2) + np.sum((rc / self.csig) ** 2)
                     + np.sum((rb / self.bsig) ** 2)) if self.n else 0.0
        return ra, rc, rb, cost

    def normal(self, R: np.ndarray, T: np.ndarray, X: np.ndarray) -> dict[str, Any]:
        """Normal-equation blocks at the current state."""
        n, t = self.n, self.t
        maps = affine_maps(self.P, R, T)
        ev = evaluate(self.P, R, T, X, maps)
        ra = np.where(self.use_a, wrap_pi(self.th - ev.theta), 0.0)
        wa = np.where(self.use_a, 1.0 / self.sig_a**2, 0.0)
        Jx = ev.jac_X(maps)  # (n, m, 3)
        Jp = ev.jac_pose(self.P, R)  # (n, m, 6)
        Jx = np.where(self.use_a[..., None], Jx, 0.0)
        Jp = np.where(self.use_a[..., None], Jp, 0.0)
        Jp4 = Jp.reshape(n, t, 2, 6)
        w4 = wa.reshape(n, t, 2)
        Npp = np.einsum("ntjp,ntj,ntjq->tpq", Jp4, w4, Jp4)
        bp = np.einsum("ntjp,ntj->tp", Jp4, (wa * ra).reshape(n, t, 2))
        Npx = np.einsum("ntjp,ntj,ntja->ntpa", Jp4, w4, Jx.reshape(n, t, 2, 3))
        Nxx = np.einsum("nma,nm,nmb->nab", Jx, wa, Jx)
        bx = np.einsum("nma,nm->na", Jx, wa * ra)
        # control points
        wc = np.where(self.use_c, 1.0 / self.csig**2, 0.0)
        rc = np.where(self.use_c, self.cxyz - X[self.ci], 0.0)
        ii = np.arange(3)
        np.add.at(Nxx, (self.ci[:, None], ii[None], ii[None]), wc)
        np.add.at(bx, self.ci, wc * rc)
        # scale bars
        d = X[self.ba] - X[self.bb]
        dist = np.linalg.norm(d, axis=1)
        e = d / np.where(dist > 0, dist, 1.0)[:, None]
        wb = np.where(self.use_b, 1.0 / self.bsig**2, 0.0)
        rb = np.where(self.use_b, self.bL - dist, 0.0)
        Bee = wb[:, None, None] * e[:, :, None] * e[:, None, :]
        np.add.at(Nxx, self.ba, Bee)
        np.add.at(Nxx, self.bb, Bee)
        np.add.at(bx, self.ba, (wb * rb)[:, None] * e)
        np.add.at(bx, self.bb, -(wb * rb)[:, None] * e)
        cost = float(np.sum(wa * ra**2) + np.sum(wc * rc**2) + np.sum(wb * rb**2))
        return {"Npp": Npp, "bp": bp, "Npx": Npx, "Nxx": Nxx, "bx": bx, "Bee": Bee,
                "cost": cost, "Jx": Jx, "Jp": Jp, "e": e, "ra": ra, "rc": rc, "rb": rb}

    def group_blocks(self, nm: dict[str, Any], lam: float) -> dict[int, dict[str, np.ndarray]]:
        """Per size class: N_GG (g,3s,3s), b_G (g,3s), N_pG (g,6t,3s), with LM damping."""
        out: dict[int, dict[str, np.ndarray]] = {}
        t = self.t
        for s, G in self.classes.items():
            g = G.shape[0]
            NGG = np.zeros((g, 3 * s, 3 * s))
            bG = np.zeros((g, 3 * s))
            NpG = np.zeros((g, 6 * t, 3 * s))
            for sl in range(s):
                r = G[:, sl]
                NGG[:, 3 * sl:3 * sl + 3, 3 * sl:3 * sl + 3] = nm["Nxx"][r]
                bG[:, 3 * sl:3 * sl + 3] = nm["bx"][r]
                NpG[:, :, 3 * sl:3 * sl + 3] = nm["Npx"][r].reshape(g, 6 * t, 3)
            if s > 1:
                sel = np.flatnonzero(self.loc_class[self.ba] == s)
                gi = self.loc_group[self.ba[sel]]
                la, lb = self.loc_slot[self.ba[sel]], self.loc_slot[self.bb[sel]]
                B = nm["Bee"][sel]
                for a in range(3):
                    for b in range(3):
                        np.add.at(NGG, (gi, 3 * la + a, 3 * lb + b), -B[:, a, b])
                        np.add.at(NGG, (gi, 3 * lb + a, 3 * la + b), -B[:, a, b])
            if lam > 0:
                dg = np.einsum("gii->gi", NGG)
                NGG = NGG + lam * np.einsum("gi,ij->gij", dg, np.eye(3 * s))
            out[s] = {"G": G, "NGG": NGG, "bG": bG, "NpG": NpG}
        return out

    def solve(self, nm: dict[str, Any], lam: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, dict[str, np.ndarray]]]:
        """LM step: (dp (t,6), dX (n,3), reduced matrix S_ff, per-class blocks incl. inverses)."""
        t = self.t
        S = np.zeros((6 * t, 6 * t))
        for i in range(t):
            S[6 * i:6 * i + 6, 6 * i:6 * i + 6] = nm["Npp"][i]
        if lam > 0:
            S[np.diag_indices(6 * t)] *= 1.0 + lam
        rhs = nm["bp"].reshape(-1).copy()
        blocks = self.group_blocks(nm, lam)
        for blk in blocks.values():
            try:
                NGGi = np.linalg.inv(blk["NGG"])
            except np.linalg.LinAlgError as exc:
                raise GeometryError("a receiver position is undetermined (too few planes and "
                                    "no control point / scale bar)", field="theta") from exc
            if not np.all(np.isfinite(NGGi)):
                raise GeometryError("a receiver position is undetermined", field="theta")
            blk["NGGi"] = NGGi
            K = blk["NpG"] @ NGGi  # (g, 6t, 3s)
            blk["K"] = K
            S -= np.einsum("gpa,gqa->pq", K, blk["NpG"])
            rhs -= np.einsum("gpa,ga->p", K, blk["bG"])
        f = np.repeat(self.free, 6)
        Sff = S[np.ix_(f, f)]
        Sff = 0.5 * (Sff + Sff.T)
        dp = np.zeros(6 * t)
        if f.any():
            dsc = np.sqrt(np.clip(np.diag(Sff), 1e-300, None))
            Ssc = Sff / np.outer(dsc, dsc)
            try:
                L = np.linalg.cholesky(Ssc)
            except np.linalg.LinAlgError as exc:
                raise GeometryError(_defect_message(Ssc, self.free), field="transmitters") \
                    from exc
            y = np.linalg.solve(L, rhs[f] / dsc)
            dp[f] = np.linalg.solve(L.T, y) / dsc
        dX = np.zeros((self.n, 3))
        for blk in blocks.values():
            G = blk["G"]
            dxg = np.einsum("gab,gb->ga", blk["NGGi"],
                            blk["bG"] - np.einsum("gpa,p->ga", blk["NpG"], dp))
            for sl in range(G.shape[1]):
                dX[G[:, sl]] = dxg[:, 3 * sl:3 * sl + 3]
        return dp.reshape(t, 6), dX, Sff, blocks


def _defect_message(Ssc: np.ndarray, free: np.ndarray) -> str:
    lam, vec = np.linalg.eigh(Ssc)
    v = vec[:, 0]
    ids = np.flatnonzero(free)
    worst = int(ids[np.argmax(np.abs(v).reshape(-1, 6).sum(1))])
    return (f"the transmitter poses are not determined (reduced normal matrix singular, "
            f"smallest scaled eigenvalue {lam[0]:.2e}); the weakest direction involves "
            f"transmitter {worst}: check the datum (control points / fixed transmitter), the "
            f"scale (scale bars), and that every transmitter sees enough receivers")


def _check_datum(datum: Datum, control: ControlPoints | None, bars: ScaleBars | None, t: int,
                 fixed_transmitter: int, ids: Sequence[str]) -> tuple[str, str, np.ndarray]:
    free = np.ones(t, bool)
    nc = 0 if control is None else control.xyz.shape[0]
    nb = 0 if bars is None else bars.length.size
    frame_ok = False
    if nc >= 3:
        c = control.xyz - control.xyz.mean(axis=0)  # type: ignore[union-attr]
        sv = np.linalg.svd(c, compute_uv=False)
        frame_ok = sv[1] > 1e-6 * max(sv[0], 1e-300)
    if datum == "auto":
        if frame_ok:
            datum = "control_points"
        elif nc == 0:
            datum = "fixed_transmitter"
        else:
            raise GeometryError(f"{nc} control point(s) do not define a frame: need >= 3 "
                                f"non-collinear control points (or none, with a fixed "
                                f"transmitter and scale bars)", field="control")
    if datum == "control_points":
        if not frame_ok:
            raise GeometryError("datum 'control_points' needs >= 3 non-collinear control "
                                "points", field="control")
        sig = control.sigma  # type: ignore[union-attr]
        text = (f"frame and scale defined by {nc} control points (weighted pseudo-"
                f"observations, sigma {sig.min():.4g}-{sig.max():.4g} mm); no transmitter "
                f"fixed" + (f"; {nb} scale-bar observations add scale information"
                            if nb else ""))
        return "control_points", text, free
    if datum == "fixed_transmitter":
        if not 0 <= fixed_transmitter < t:
            raise DataError(f"fixed_transmitter {fixed_transmitter} is not in 0..{t - 1}",
                            field="fixed_transmitter")
        if nb == 0 and nc < 2:
            raise GeometryError("angles alone carry no scale: give scale-bar observations "
                                "(or control points)", field="scale_bars")
        free[fixed_transmitter] = False
        text = (f"transmitter {ids[fixed_transmitter]} fixed at its given pose (R, T: its "
                f"frame is the global frame); scale from {nb} scale-bar observation(s)"
                + (f" and {nc} control point(s)" if nc else ""))
        return "fixed_transmitter", text, free
    raise DataError(f"unknown datum {datum!r} (use 'auto', 'control_points' or "
                    f"'fixed_transmitter')", field="datum")


def calibrate_orientation(transmitters: Sequence[Transmitter], theta: np.ndarray,
                          sigma: Any, *, control: ControlPoints | None = None,
                          scale_bars: ScaleBars | None = None, datum: Datum = "auto",
                          fixed_transmitter: int = 0,
                          transmitter_ids: Sequence[str] | None = None,
                          receiver_start: np.ndarray | None = None,
                          alpha: float = 0.001, data_snooping: bool = True,
                          max_rejections: int | None = None, max_iter: int = 100,
                          tol: float = 1e-10, scale_covariance: bool = True,
                          test_alpha: float = 0.05) -> OrientationResult:
    """Bundle-adjust every transmitter pose.

    transmitters: start values (nominal poses) with the transmitters' plane parameters (kept
        fixed). theta: (n, t, 2) scan angles in rad of n receiver positions (NaN = not seen).
    sigma: angle standard deviation (rad), scalar / (t, 2) / (n, t, 2).
    control / scale_bars: see :class:`ControlPoints`, :class:`ScaleBars`.
    datum: "auto" (control points if >= 3 non-collinear, else fixed transmitter + scale bars),
        "control_points", "fixed_transmitter" (``fixed_transmitter`` index).
    receiver_start: (n, 3) start coordinates; default: control coordinates, else positioned
        from the nominal poses.
    alpha: Baarda data-snooping level (default 0.001); max_rejections: default 10 % of the
        observations. tol: relative cost change for convergence. scale_covariance: multiply
        the covariance by the a-posteriori variance factor s0^2.
    test_alpha: level of the global chi-square test.
    """
    trs = list(transmitters)
    P, R0, T0 = stack_transmitters(trs)
    t = P.shape[0]
    ids = tuple(transmitter_ids) if transmitter_ids is not None else tuple(
        f"T{i + 1}" for i in range(t))
    if len(ids) != t:
        raise DataError(f"{len(ids)} transmitter ids for {t} transmitters",
                        field="transmitter_ids")
    th = np.asarray(theta, float)
    if th.ndim != 3 or th.shape[1:] != (t, 2):
        raise DataError(f"theta must have shape (n, {t}, 2), got {th.shape}", field="theta")
    if np.any(np.isinf(th)):
        raise DataError("theta contains infinite values (NaN = not seen)", field="theta")
    n = th.shape[0]
    sig = np.asarray(sigma, float)
    try:
        sig = np.broadcast_to(sig if sig.ndim != 2 else sig[None], (n, t, 2)).reshape(n, 2 * t)
    except ValueError as exc:
        raise DataError("sigma must be a scalar, (t, 2) or (n, t, 2) (rad)",
                        field="sigma") from exc
    if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
        raise DataError("sigma must be finite and > 0 (rad)", field="sigma")
    for name, obj in (("control", control), ("scale_bars", scale_bars)):
        if obj is None:
            continue
        idx = (obj.receiver if isinstance(obj, ControlPoints)
               else np.concatenate([obj.first, obj.second]))
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise DataError(f"{name} refers to receivers outside 0..{n - 1}", field=name)
    datum_type, datum_text, free = _check_datum(datum, control, scale_bars, t,
                                                fixed_transmitter, ids)
    th2 = th.reshape(n, 2 * t)
    seen = np.isfinite(th2)
    # every free transmitter needs enough observations
    per_tr = seen.reshape(n, t, 2)
    for i in range(t):
        nrec = int(np.sum(per_tr[:, i].any(axis=1)))
        nang = int(per_tr[:, i].sum())
        if free[i] and (nrec < 3 or nang < 6):
            raise GeometryError(f"transmitter {ids[i]} sees only {nrec} receivers ({nang} "
                                f"angles): its 6 pose parameters need >= 3 receivers and >= 6 "
                                f"angles", field="theta")
    is_ctrl = np.zeros(n, bool)
    if control is not None:
        is_ctrl[control.receiver] = True
    weak = np.flatnonzero((seen.sum(axis=1) < 3) & ~is_ctrl)
    if weak.size:
        raise DataError(f"receivers {weak.tolist()[:20]} are seen by fewer than 3 planes and "
                        f"are not control points; their positions are undetermined",
                        field="theta")

    # start values of the receivers
    X = np.zeros((n, 3))
    if receiver_start is not None:
        X = np.array(receiver_start, float)
        if X.shape != (n, 3) or not np.all(np.isfinite(X)):
            raise DataError(f"receiver_start must be finite with shape ({n}, 3)",
                            field="receiver_start")
    else:
        from metrology.wmps.positioning import position

        todo = np.flatnonzero(~is_ctrl)
        if todo.size:
            res = position(trs, th[todo], method="angle", sigma=sig.reshape(n, t, 2)[todo],
                           min_planes=3, max_condition=1e8)
            bad = todo[res.status != "ok"]
            if bad.size:
                raise DataError(f"receivers {bad.tolist()[:20]} cannot be positioned from the "
                                f"nominal poses (give receiver_start or better start poses)",
                                field="theta")
            X[todo] = res.positions
        if control is not None:
            X[control.receiver] = control.xyz

    prob = _Problem(P, th2, sig, control, scale_bars, free)
    n_obs_total = prob.n_obs()
    if max_rejections is None:
        max_rejections = max(1, n_obs_total // 10)
    crit = baarda_critical(alpha)
    R, T = R0.copy(), T0.copy()
    rejected: list[dict[str, Any]] = []
    total_iter = 0
    history: list[float] = []
    termination = ""
    converged = False

    while True:
        dof = prob.n_obs() - prob.n_unknowns()
        if dof < 0:
            raise GeometryError(f"{prob.n_obs()} observations for {prob.n_unknowns()} "
                                f"unknowns: the network is underdetermined", field="theta")
        R, T, X, it, converged, termination, hist = _adjust(prob, R, T, X, max_iter, tol)
        total_iter += it
        history += hist
        st = _quality(prob, R, T, X)
        if not (data_snooping and converged) or len(rejected) >= max_rejections:
            break
        cand = [(np.nan_to_num(np.abs(st["wa"]), nan=0.0), "angle"),
                (np.nan_to_num(np.abs(st["wc"]), nan=0.0), "control"),
                (np.nan_to_num(np.abs(st["wb"]), nan=0.0), "scale_bar")]
        best = max(((a.max(initial=0.0), kind, a) for a, kind in cand), key=lambda z: z[0])
        if best[0] <= crit:
            break
        kind, arr = best[1], best[2]
        pos = np.unravel_index(int(np.argmax(arr)), arr.shape)
        entry: dict[str, Any] = {"kind": kind, "w": float(best[0])}
        if kind == "angle":
            rcv, mm = int(pos[0]), int(pos[1])
            entry.update(receiver=rcv, transmitter=ids[mm // 2], plane=mm % 2,
                         residual=float(st["ra"][rcv, mm]))
            prob.use_a[rcv, mm] = False
        elif kind == "control":
            ci, ax = int(pos[0]), int(pos[1])
            entry.update(control_index=ci, receiver=int(prob.ci[ci]), axis="xyz"[ax],
                         residual=float(st["rc"][ci, ax]))
            prob.use_c[ci, ax] = False
        else:
            bi = int(pos[0])
            entry.update(bar=bi, receivers=[int(prob.ba[bi]), int(prob.bb[bi])],
                         residual=float(st["rb"][bi]))
            prob.use_b[bi] = False
        rejected.append(entry)

    if not converged:
        raise ConvergenceError(f"orientation bundle adjustment did not converge: {termination}",
                               field="theta")
    dof = prob.n_obs() - prob.n_unknowns()
    gt = global_test(st["vtpv"], dof, test_alpha)
    s0sq = gt.variance_factor if dof > 0 else float("nan")
    fac = s0sq if (scale_covariance and dof > 0) else 1.0
    Cp = st["Qpp"] * fac
    Cx = st["Qxx"] * fac
    trs_out = tuple(Transmitter(P[i], R[i], T[i]) for i in range(t))
    cal = WmpsCalibration(
        transmitters=trs_out, covariance=Cp, parameter_names=pose_parameter_names(ids),
        datum=datum_text, datum_type=datum_type, variance_factor=float(s0sq), dof=int(dof),
        transmitter_ids=ids, fixed=tuple(int(i) for i in np.flatnonzero(~free)),
        meta={"covariance_scaled_by_variance_factor": bool(scale_covariance and dof > 0),
              "n_receivers": int(n), "n_control_points": int(prob.ci.size),
              "n_scale_bars": int(prob.bL.size), "n_rejected": len(rejected)})

    def nanif(a: np.ndarray, use: np.ndarray) -> np.ndarray:
        return np.where(use, a, np.nan)

    return OrientationResult(
        calibration=cal, receiver_positions=X, receiver_covariance=Cx,
        angle_residuals=nanif(st["ra"], prob.use_a).reshape(n, t, 2),
        angle_w=st["wa"].reshape(n, t, 2), angle_redundancy=st["red_a"].reshape(n, t, 2),
        control_residuals=nanif(st["rc"], prob.use_c), control_w=st["wc"],
        control_redundancy=st["red_c"], scale_residuals=nanif(st["rb"], prob.use_b),
        scale_w=st["wb"], scale_redundancy=st["red_b"], global_test=gt,
        variance_factor=float(s0sq), dof=int(dof), n_observations=prob.n_obs(),
        n_unknowns=prob.n_unknowns(), rejected=tuple(rejected), iterations=total_iter,
        converged=converged, termination=termination, datum=datum_text, datum_type=datum_type,
        alpha=float(alpha), critical_value=crit, history=tuple(history))


def _adjust(prob: _Problem, R: np.ndarray, T: np.ndarray, X: np.ndarray, max_iter: int,
            tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, bool, str, list[float]]:
    """Levenberg-Marquardt on the Schur-reduced system."""
    lam = 1e-4
    nm = prob.normal(R, T, X)
    cost = nm["cost"]
    hist = [cost]
    for it in range(1, max_iter + 1):
        while True:
            dp, dX, _, _ = prob.solve(nm, lam)
            Rn = _exp_so3(dp[:, :3]) @ R
            Tn = T + dp[:, 3:]
            Xn = X + dX
            _, _, _, cost_n = prob.residuals(Rn, Tn, Xn)
            if np.isfinite(cost_n) and cost_n <= cost * (1 + 1e-12):
                break
            lam *= 10.0
            if lam > 1e12:
                return R, T, X, it, False, "damping exceeded 1e12 without a cost decrease", hist
        R, T, X = Rn, Tn, Xn
        dec = cost - cost_n
        lam = max(lam / 10.0, 1e-12)
        nm = prob.normal(R, T, X)
        cost = nm["cost"]
        hist.append(cost)
        step = max(float(np.max(np.abs(dp[:, :3]), initial=0.0)) * 1e3,
                   float(np.max(np.abs(dp[:, 3:]), initial=0.0)),
                   float(np.max(np.abs(dX), initial=0.0)))
        if dec <= tol * max(cost, 1e-300) or step < 1e-9:
            rel = dec / max(cost, 1e-300)
            return R, T, X, it, True, (f"converged: relative cost change {rel:.1e}, largest "
                                       f"step {step:.1e} mm (rad x 1000)"), hist
    return R, T, X, max_iter, False, f"no convergence within {max_iter} iterations", hist


def _quality(prob: _Problem, R: np.ndarray, T: np.ndarray, X: np.ndarray) -> dict[str, Any]:
    """Cofactor blocks, redundancy numbers and standardised residuals at the solution."""
    n, t = prob.n, prob.t
    nm = prob.normal(R, T, X)
    _, _, Sff, blocks = prob.solve(nm, 0.0)
    f = np.repeat(prob.free, 6)
    Qpp = np.zeros((6 * t, 6 * t))
    if f.any():
        Qff = np.linalg.inv(Sff)
        Qpp[np.ix_(f, f)] = 0.5 * (Qff + Qff.T)
    QpX = np.zeros((n, 6 * t, 3))
    Qxx = np.zeros((n, 3, 3))
    Qbar = np.zeros((prob.bL.size, 3, 3))  # Q between the two ends of each bar
    for s, blk in blocks.items():
        G, NGGi, K = blk["G"], blk["NGGi"], blk["K"]
        QpG = -Qpp @ K  # (g, 6t, 3s)
        QGG = NGGi - np.einsum("gpa,gpb->gab", K, QpG)  # NGGi + K^T Qpp K
        for sl in range(s):
            QpX[G[:, sl]] = QpG[:, :, 3 * sl:3 * sl + 3]
            Qxx[G[:, sl]] = QGG[:, 3 * sl:3 * sl + 3, 3 * sl:3 * sl + 3]
        if s > 1:
            sel = np.flatnonzero(prob.loc_class[prob.ba] == s)
            gi = prob.loc_group[prob.ba[sel]]
            la, lb = prob.loc_slot[prob.ba[sel]], prob.loc_slot[prob.bb[sel]]
            rows = 3 * la[:, None] + np.arange(3)[None]
            cols = 3 * lb[:, None] + np.arange(3)[None]
            Qbar[sel] = QGG[gi[:, None, None], rows[:, :, None], cols[:, None, :]]
    Qxx = 0.5 * (Qxx + np.swapaxes(Qxx, 1, 2))
    # angle observations
    Jx, Jp = nm["Jx"], nm["Jp"]  # (n, m, 3), (n, m, 6)
    tr_of = np.arange(prob.m) // 2
    Qpp_i = np.stack([Qpp[6 * i:6 * i + 6, 6 * i:6 * i + 6] for i in range(t)])  # (t,6,6)
    QpX_i = QpX.reshape(n, t, 6, 3)[:, tr_of]  # (n, m, 6, 3)
    h = (np.einsum("nmp,mpq,nmq->nm", Jp, Qpp_i[tr_of], Jp)
         + 2.0 * np.einsum("nmp,nmpa,nma->nm", Jp, QpX_i, Jx)
         + np.einsum("nma,nab,nmb->nm", Jx, Qxx, Jx)) / prob.sig_a**2
    red_a = np.where(prob.use_a, redundancy_numbers(h), np.nan)
    wa = np.where(prob.use_a, standardised_residuals(nm["ra"], prob.sig_a,
                                                     np.nan_to_num(red_a)), np.nan)
    # control observations
    hc = np.einsum("cii->ci", Qxx[prob.ci]) / prob.csig**2 if prob.ci.size else np.zeros((0, 3))
    red_c = np.where(prob.use_c, redundancy_numbers(hc), np.nan)
    wc = np.where(prob.use_c, standardised_residuals(nm["rc"], prob.csig,
                                                     np.nan_to_num(red_c)), np.nan)
    # scale bars
    e = nm["e"]
    if prob.bL.size:
        qa = np.einsum("ni,nij,nj->n", e, Qxx[prob.ba], e)
        qb = np.einsum("ni,nij,nj->n", e, Qxx[prob.bb], e)
        qab = np.einsum("ni,nij,nj->n", e, Qbar, e)
        hb = (qa + qb - 2.0 * qab) / prob.bsig**2
    else:
        hb = np.zeros(0)
    red_b = np.where(prob.use_b, redundancy_numbers(hb), np.nan)
    wb = np.where(prob.use_b, standardised_residuals(nm["rb"], prob.bsig,
                                                     np.nan_to_num(red_b)), np.nan)
    vtpv = float(np.sum(np.where(prob.use_a, nm["ra"] / prob.sig_a, 0.0) ** 2)
                 + np.sum(np.where(prob.use_c, nm["rc"] / prob.csig, 0.0) ** 2)
                 + np.sum(np.where(prob.use_b, nm["rb"] / prob.bsig, 0.0) ** 2))
    return {"Qpp": Qpp, "Qxx": Qxx, "ra": nm["ra"], "rc": nm["rc"], "rb": nm["rb"],
            "wa": wa, "wc": wc, "wb": wb, "red_a": red_a, "red_c": red_c, "red_b": red_b,
            "vtpv": vtpv}
