"""The stored result of a self-calibration: what measurement (trilateration) needs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from metrology._json import array_or_nan, jsonable
from metrology.multilateration.model import columns_from_names


@dataclass(frozen=True, eq=False)
class MultilaterationCalibration:
    """A calibration version of a multilateration network (lengths in mm).

    Attributes
    ----------
    stations : (n, 3) station coordinates B_i in the datum frame.
    home : (3,) home point P_0.
    dead_paths : (n,) |P_0 - B_i|, the length each interferometer had at the home point.
    parameter_names : names of the estimated system parameters ('x2', ..., 'x0', 'y0', 'z0');
        the digit is the station number (1-based), 0 the home point.
    covariance : (p, p) a-posteriori covariance (s0^2-scaled) of those parameters, mm^2.
    datum : {"type": "321" | "free", "description": str, ...}.
    variance_factor : s0^2 of the adjustment (dimensionless).
    dof : degrees of freedom of the adjustment.
    """

    stations: np.ndarray
    home: np.ndarray
    dead_paths: np.ndarray
    parameter_names: tuple[str, ...]
    covariance: np.ndarray
    datum: dict[str, Any] = field(default_factory=dict)
    variance_factor: float = 1.0
    dof: int = 0

    @property
    def n_stations(self) -> int:
        return int(self.stations.shape[0])

    @property
    def parameter_columns(self) -> np.ndarray:
        """Column of each parameter in q = [B_1..B_n, P_0] (3n + 3,)."""
        return columns_from_names(list(self.parameter_names), self.n_stations)

    def full_covariance(self) -> np.ndarray:
        """Covariance (3n + 3, 3n + 3) of q = [B_1..B_n, P_0]; datum-fixed entries are 0."""
        n = self.n_stations
        cols = self.parameter_columns
        Q = np.zeros((3 * n + 3, 3 * n + 3))
        Q[np.ix_(cols, cols)] = self.covariance
        return Q

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (lists and floats); :meth:`from_dict` restores it exactly."""
        return {
            "stations": jsonable(self.stations),
            "home": jsonable(self.home),
            "dead_paths": jsonable(self.dead_paths),
            "parameter_names": list(self.parameter_names),
            "covariance": jsonable(self.covariance),
            "datum": jsonable(self.datum),
            "variance_factor": jsonable(self.variance_factor),
            "dof": int(self.dof),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MultilaterationCalibration:
        """Inverse of :meth:`to_dict` (None -> NaN)."""
        stations = array_or_nan(d["stations"]).reshape(-1, 3)
        names = tuple(d["parameter_names"])
        vf = d.get("variance_factor")
        return cls(
            stations=stations,
            home=array_or_nan(d["home"]).reshape(3),
            dead_paths=array_or_nan(d["dead_paths"]).reshape(-1),
            parameter_names=names,
            covariance=array_or_nan(d["covariance"]).reshape(len(names), len(names)),
            datum=dict(d.get("datum") or {}),
            variance_factor=float("nan") if vf is None else float(vf),
            dof=int(d.get("dof", 0)),
        )
