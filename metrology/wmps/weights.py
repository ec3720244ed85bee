"""Dynamic per-region, per-plane weights from fixed reference receivers (the paper's sec. 2).

Reference receivers sit still in different regions of the workspace and are scanned
repeatedly. For each reference and each transmitter plane the scatter of its scan angles is
that region's angle noise ``sigma`` (rad). A receiver measured in a region gets
``w = 1 / sigma^2`` from the reference(s) there:

* ``"nearest"`` (the paper's rule): the sigma of the nearest reference (Euclidean distance in
  the global frame, mm) that saw that plane;
* ``"idw"``: inverse-distance weighting of the *variances*,
  ``sigma^2(X) = sum_r d_r^-p sigma_r^2 / sum_r d_r^-p`` (default p = 2).

Weights are estimates (:meth:`ReferenceField.dof_at`). A sigma from S scans has
``S - 1`` degrees of freedom (``s^2 ~ sigma^2 chi^2(S-1) / (S-1)``), i.e. a relative standard
uncertainty ``u_rel = 1 / sqrt(2 (S - 1))``. Carried to a point at distance d (m) from the
reference it was taken from, the relative uncertainty grows by an explicit model term
``g`` per metre (``sigma_growth_per_m``, default 0 = the field is taken as constant around
each reference)::

    u_rel^2(d) = 1 / (2 nu_ref) + (g d)^2,      nu(d) = 1 / (2 u_rel^2(d))

(the GUM's effective dof of an uncertain uncertainty). For "idw" the blend of several
references' variances gets its dof by Welch-Satterthwaite and d is the distance to the
nearest reference that saw the plane. ``g`` describes how far the reference's sigma can be
trusted away from it; it does not bias the sigma itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from metrology._json import array_or_nan, jsonable
from metrology.errors import DataError
from metrology.wmps.model import Transmitter, wrap_2pi, wrap_pi

if TYPE_CHECKING:  # pragma: no cover
    from metrology.wmps.orientation import WmpsCalibration

__all__ = ["ReferenceField", "reference_sigma"]

WeightRule = Literal["nearest", "idw"]


def reference_sigma(scans: np.ndarray, *, min_scans: int = 3
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-reference per-plane angle scatter from repeated scans.

    scans: (r, s, t, 2) scan angles in rad (NaN = plane not seen in that scan).
    Returns ``(sigma, mean, count)``, each (r, t, 2): the sample standard deviation (ddof=1,
    rad) of the wrapped deviations from the circular mean, the circular mean in [0, 2 pi),
    and the number of valid scans. sigma is NaN where fewer than ``min_scans`` scans saw it.
    """
    S = np.asarray(scans, float)
    if S.ndim != 4 or S.shape[-1] != 2:
        raise DataError(f"reference scans must have shape (r, s, t, 2), got {S.shape}",
                        field="reference_scans")
    if np.any(np.isinf(S)):
        raise DataError("reference scans contain infinite values", field="reference_scans")
    if min_scans < 2:
        raise DataError("min_scans must be >= 2 to estimate a scatter", field="min_scans")
    ok = np.isfinite(S)
    cnt = ok.sum(axis=1)
    Sz = np.where(ok, S, 0.0)
    with np.errstate(invalid="ignore"):
        mean = np.arctan2(np.where(ok, np.sin(Sz), 0).sum(1), np.where(ok, np.cos(Sz), 0).sum(1))
        dev = np.where(ok, wrap_pi(Sz - mean[:, None]), 0.0)
        m1 = dev.sum(1) / np.maximum(cnt, 1)
        var = (np.where(ok, (dev - m1[:, None]) ** 2, 0.0).sum(1)) / np.maximum(cnt - 1, 1)
    sigma = np.where(cnt >= min_scans, np.sqrt(var), np.nan)
    mean = np.where(cnt > 0, wrap_2pi(mean + m1), np.nan)
    return sigma, mean, cnt


@dataclass(frozen=True, eq=False)
class ReferenceField:
    """Angle-noise field sampled at reference receivers.

    positions: (r, 3) global mm. sigma: (r, t, 2) rad (NaN = that reference has no estimate
    for that plane). n_scans: (r, t, 2) scans behind each sigma. floor: lower bound (rad)
    applied to every sigma (a reference that happened to scatter very little must not get an
    infinite weight).
    """

    positions: np.ndarray
    sigma: np.ndarray
    n_scans: np.ndarray
    floor: float = 0.0
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, float)
        sig = np.asarray(self.sigma, float)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 1:
            raise DataError(f"reference positions must have shape (r, 3), r >= 1, got "
                            f"{pos.shape}", field="reference_positions")
        if not np.all(np.isfinite(pos)):
            raise DataError("reference positions contain non-finite values",
                            field="reference_positions")
        if sig.ndim != 3 or sig.shape[0] != pos.shape[0] or sig.shape[2] != 2:
            raise DataError(f"reference sigma must have shape ({pos.shape[0]}, t, 2), got "
                            f"{sig.shape}", field="reference_scans")
        if np.any(sig[np.isfinite(sig)] < 0):
            raise DataError("reference sigma must be >= 0", field="reference_scans")
        if not np.any(np.isfinite(sig)):
            raise DataError("no reference receiver has a usable scatter estimate (too few "
                            "scans per plane)", field="reference_scans")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "sigma", sig)
        object.__setattr__(self, "n_scans", np.asarray(self.n_scans, int))

    @property
    def n_transmitters(self) -> int:
        return int(self.sigma.shape[1])

    @classmethod
    def from_scans(cls, scans: np.ndarray, positions: np.ndarray | None = None, *,
                   transmitters: Sequence[Transmitter] | WmpsCalibration | None = None,
                   min_scans: int = 3, floor: float = 0.0) -> ReferenceField:
        """Build from a session's own reference scans (r, s, t, 2) rad.

        If ``positions`` (r, 3) mm is None, the references are positioned from their
        circular-mean scan angles with the unweighted angle-domain solver (needs
        ``transmitters``); a reference that cannot be positioned raises DataError.
        """
        sigma, mean, cnt = reference_sigma(scans, min_scans=min_scans)
        notes: list[str] = []
        if positions is None:
            if transmitters is None:
                raise DataError("reference positions or transmitters are needed to place the "
                                "reference receivers", field="reference_positions")
            from metrology.wmps.positioning import position

            res = position(transmitters, mean, method="angle",
                           sigma=np.where(np.isfinite(sigma), sigma, np.nanmedian(sigma))
                           / np.sqrt(np.maximum(cnt, 1)))
            bad = np.flatnonzero(res.status != "ok")
            if bad.size:
                raise DataError(f"reference receivers {bad.tolist()} could not be positioned "
                                f"({', '.join(sorted(set(res.status[bad].tolist())))})",
                                field="reference_scans")
            positions = res.positions
            notes.append("reference positions estimated from their mean scan angles")
        return cls(np.asarray(positions, float), sigma, cnt, floor=floor, notes=tuple(notes))

    def sigma_at(self, X: np.ndarray, rule: WeightRule = "nearest", *, power: float = 2.0
                 ) -> tuple[np.ndarray, list[str]]:
        """Angle sigma (k, t, 2) rad at global points X (k, 3) mm, and notes on fallbacks.

        A plane that no reference saw gets the largest sigma of any reference (conservative,
        reported in the notes).
        """
        X = np.asarray(X, float)
        sig = np.maximum(self.sigma, self.floor)
        t = sig.shape[1]
        Xf = np.where(np.isfinite(X), X, 0.0)
        d2 = ((Xf[:, None, :] - self.positions[None]) ** 2).sum(-1)  # (k, r)
        valid = np.isfinite(sig)
        out = np.empty((X.shape[0], t, 2))
        notes: list[str] = []
        fallback = float(np.nanmax(sig))
        if rule == "nearest":
            if valid.all():
                idx = np.argmin(d2, axis=1)
                out[:] = sig[idx]
            else:
                for i in range(t):
                    for j in range(2):
                        vr = valid[:, i, j]
                        if not vr.any():
                            out[:, i, j] = fallback
                            notes.append(f"no reference saw transmitter {i} plane {j}: "
                                         f"sigma set to the largest reference sigma")
                            continue
                        dd = np.where(vr[None], d2, np.inf)
                        out[:, i, j] = sig[np.argmin(dd, axis=1), i, j]
        elif rule == "idw":
            if power <= 0:
                raise DataError("idw power must be > 0", field="idw_power")
            dist = np.sqrt(d2)
            exact = dist <= 1e-9
            with np.errstate(divide="ignore"):
                w = np.where(exact, 0.0, dist ** (-power))
            has_exact = exact.any(axis=1)
            w = np.where(has_exact[:, None], exact.astype(float), w)
            var = np.where(valid, sig, 0.0) ** 2  # (r, t, 2)
            num = np.einsum("kr,rtj->ktj", w, var)
            den = np.einsum("kr,rtj->ktj", w, valid.astype(float))
            with np.errstate(invalid="ignore", divide="ignore"):
                out = np.sqrt(num / den)
            miss = ~np.isfinite(out)
            if miss.any():
                # an exact hit on a reference without that plane: fall back to the others
                w2 = np.where(exact, 0.0, np.where(exact, 0.0, dist ** (-power)))
                num2 = np.einsum("kr,rtj->ktj", w2, var)
                den2 = np.einsum("kr,rtj->ktj", w2, valid.astype(float))
                with np.errstate(invalid="ignore", divide="ignore"):
                    alt = np.sqrt(num2 / den2)
                out = np.where(miss, alt, out)
                still = ~np.isfinite(out)
                if still.any():
                    out[still] = fallback
                    notes.append("some planes have no reference scatter: sigma set to the "
                                 "largest reference sigma")
        else:
            raise DataError(f"unknown weight rule {rule!r} (use 'nearest' or 'idw')",
                            field="weight_rule")
        return out, notes

    def dof_at(self, X: np.ndarray, rule: WeightRule = "nearest", *, power: float = 2.0,
               growth_per_m: float = 0.0) -> np.ndarray:
        """Degrees of freedom (k, t, 2) of the sigma that :meth:`sigma_at` gives at X (mm).

        ``n_scans - 1`` of the reference(s) behind each sigma (Welch-Satterthwaite for the
        "idw" blend), reduced by the distance term ``growth_per_m`` (relative sigma
        uncertainty per metre, module docstring). ``inf`` = sigma taken as exact.
        """
        if not (np.isfinite(growth_per_m) and growth_per_m >= 0):
            raise DataError("sigma_growth_per_m must be finite and >= 0",
                            field="sigma_growth_per_m")
        X = np.asarray(X, float)
        sig = np.maximum(self.sigma, self.floor)
        valid = np.isfinite(sig)
        nu_ref = np.where(valid, np.maximum(self.n_scans - 1, 1), 0).astype(float)
        Xf = np.where(np.isfinite(X), X, 0.0)
        dist = np.sqrt(((Xf[:, None, :] - self.positions[None]) ** 2).sum(-1))  # (k, r) mm
        dd = np.where(valid[None], dist[:, :, None, None], np.inf)  # (k, r, t, 2)
        near = np.argmin(dd, axis=1)  # (k, t, 2)
        d_near = np.take_along_axis(dd, near[:, None], axis=1)[:, 0]
        nu0 = np.take_along_axis(np.broadcast_to(nu_ref[None], dd.shape), near[:, None],
                                 axis=1)[:, 0]
        if rule == "idw":
            if power <= 0:
                raise DataError("idw power must be > 0", field="idw_power")
            exact = dist <= 1e-9
            with np.errstate(divide="ignore"):
                w = np.where(exact, 0.0, dist ** (-power))
            w = np.where(exact.any(axis=1)[:, None], exact.astype(float), w)
            a = w[:, :, None, None] * np.where(valid, sig, 0.0)[None] ** 2  # (k, r, t, 2)
            with np.errstate(invalid="ignore", divide="ignore"):
                den = np.where(valid[None], a**2 / np.where(nu_ref > 0, nu_ref, 1.0)[None],
                               0.0).sum(1)
                nu_b = a.sum(1) ** 2 / den
            nu0 = np.where(np.isfinite(nu_b) & (nu_b > 0), nu_b, nu0)
        elif rule != "nearest":
            raise DataError(f"unknown weight rule {rule!r} (use 'nearest' or 'idw')",
                            field="weight_rule")
        # planes no reference saw: the largest sigma of any reference, with its dof
        if not valid.all():
            flat = np.where(valid, sig, -np.inf).reshape(-1)
            nu_fb = float(nu_ref.reshape(-1)[int(np.argmax(flat))])
            none = ~valid.any(axis=0)  # (t, 2)
            nu0 = np.where(none[None], nu_fb, nu0)
            d_near = np.where(none[None], 0.0, d_near)
        u2 = 1.0 / (2.0 * nu0) + (growth_per_m * d_near / 1000.0) ** 2
        return 1.0 / (2.0 * u2)

    def to_dict(self) -> dict[str, Any]:
        return {"positions": jsonable(self.positions), "sigma": jsonable(self.sigma),
                "n_scans": self.n_scans.tolist(), "floor": float(self.floor),
                "notes": list(self.notes)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ReferenceField:
        return cls(array_or_nan(d["positions"]), array_or_nan(d["sigma"]),
                   np.array(d["n_scans"], int), floor=float(d.get("floor", 0.0)),
                   notes=tuple(d.get("notes", ())))
