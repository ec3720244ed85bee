"""A stored wMPS orientation calibration: transmitter poses with their full covariance."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from metrology._json import array_or_nan, jsonable
from metrology.errors import DataError
from metrology.wmps.model import Transmitter

__all__ = ["PARAMETERISATION", "WmpsCalibration", "pose_parameter_names"]

PARAMETERISATION = (
    "per transmitter 6 parameters (rot_x, rot_y, rot_z, T_x, T_y, T_z): a left rotation vector "
    "delta (rad) with R = Exp([delta]_x) R_hat and a translation dT (mm) with T = T_hat + dT; "
    "p = R X + T maps global X (mm) into the transmitter frame; covariance rows/columns follow "
    "parameter_names"
)

_POSE = ("rot_x", "rot_y", "rot_z", "T_x", "T_y", "T_z")


def pose_parameter_names(ids: Sequence[str]) -> tuple[str, ...]:
    """``("<id>.rot_x", ..., "<id>.T_z")`` for every transmitter id."""
    return tuple(f"{i}.{p}" for i in ids for p in _POSE)


@dataclass(frozen=True, eq=False)
class WmpsCalibration:
    """Orientation calibration of a wMPS network (one calibration version).

    transmitters: poses (R, T: global -> transmitter) with their fixed plane parameters.
    covariance: (6t, 6t) covariance of the pose parameters (units rad and mm, see
        ``PARAMETERISATION``); rows of a datum-fixed transmitter are zero.
    datum: human-readable statement of what defines the frame; datum_type:
        ``"control_points"`` or ``"fixed_transmitter"``; fixed: indices of fixed transmitters.
    variance_factor: a-posteriori s0^2 of the adjustment; dof: its degrees of freedom.
    """

    transmitters: tuple[Transmitter, ...]
    covariance: np.ndarray
    parameter_names: tuple[str, ...]
    datum: str
    datum_type: str
    variance_factor: float
    dof: int
    transmitter_ids: tuple[str, ...]
    fixed: tuple[int, ...] = ()
    parameterisation: str = PARAMETERISATION
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        trs = tuple(self.transmitters)
        t = len(trs)
        if t == 0:
            raise DataError("a calibration needs at least one transmitter", field="transmitters")
        C = np.array(self.covariance, dtype=float, copy=True)
        if C.shape != (6 * t, 6 * t):
            raise DataError(f"covariance must have shape ({6 * t}, {6 * t}), got {C.shape}",
                            field="covariance")
        if not np.all(np.isfinite(C)):
            raise DataError("covariance contains non-finite values", field="covariance")
        ids = tuple(str(i) for i in self.transmitter_ids)
        if len(ids) != t or len(set(ids)) != t:
            raise DataError("transmitter_ids must be unique, one per transmitter",
                            field="transmitter_ids")
        names = tuple(self.parameter_names)
        if len(names) != 6 * t:
            raise DataError(f"parameter_names must have {6 * t} entries", field="parameter_names")
        C.setflags(write=False)
        object.__setattr__(self, "transmitters", trs)
        object.__setattr__(self, "covariance", C)
        object.__setattr__(self, "transmitter_ids", ids)
        object.__setattr__(self, "parameter_names", names)
        object.__setattr__(self, "fixed", tuple(int(i) for i in self.fixed))

    @property
    def n_transmitters(self) -> int:
        return len(self.transmitters)

    @property
    def sigmas(self) -> np.ndarray:
        """Standard deviations (6t,) of the pose parameters (rad, mm)."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, WmpsCalibration):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = object.__hash__

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict; ``from_dict(to_dict())`` restores every float bit for bit."""
        vf = self.variance_factor
        return {
            "kind": "wmps_orientation_calibration",
            "transmitter_ids": list(self.transmitter_ids),
            "transmitters": [tr.to_dict() for tr in self.transmitters],
            "covariance": self.covariance.tolist(),
            "parameter_names": list(self.parameter_names),
            "parameterisation": self.parameterisation,
            "datum": self.datum,
            "datum_type": self.datum_type,
            "fixed": list(self.fixed),
            "variance_factor": float(vf) if math.isfinite(vf) else None,
            "dof": int(self.dof),
            "meta": jsonable(self.meta),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WmpsCalibration:
        try:
            vf = d["variance_factor"]
            return cls(
                transmitters=tuple(Transmitter.from_dict(x) for x in d["transmitters"]),
                covariance=array_or_nan(d["covariance"]),
                parameter_names=tuple(d["parameter_names"]),
                datum=str(d["datum"]),
                datum_type=str(d["datum_type"]),
                variance_factor=float("nan") if vf is None else float(vf),
                dof=int(d["dof"]),
                transmitter_ids=tuple(d["transmitter_ids"]),
                fixed=tuple(d.get("fixed", ())),
                parameterisation=str(d.get("parameterisation", PARAMETERISATION)),
                meta=dict(d.get("meta", {})),
            )
        except KeyError as exc:
            raise DataError(f"calibration dict misses key {exc}", field=str(exc)) from exc
