"""The stored result of a self-calibration: what measurement (trilateration) needs.

Coverage (docs/DESIGN.md, "Coverage convention"): the stored covariance is s0^2-scaled, so
its p-regions use k^2 = d F(p; d, dof) (:mod:`metrology.adjustment.coverage`) with the
calibration's dof (:attr:`MultilaterationCalibration.coverage_dof`; infinite when no
variance factor was estimated).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from metrology._json import array_or_nan, jsonable
from metrology.adjustment.coverage import (
    PROBABILITY,
    coverage_dof,
    coverage_factor,
    region_radius,
)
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

    @property
    def coverage_dof(self) -> float:
        """dof of the covariance's variance factor (inf: a-priori, chi-square factors)."""
        return coverage_dof(self.variance_factor, self.dof)

    def station_regions(self, p: float = PROBABILITY) -> list[dict[str, Any]]:
        """The p-region of each station (and the home point, last) in its free coordinates.

        Per entry: ``coordinates`` (the parameter names, 0-3 of them), ``dims`` d, ``k``
        (k^2 = d F(p; d, dof)) and ``radius`` (largest semi-axis k sqrt(lambda_max), mm;
        None for a station without free coordinates).
        """
        return station_regions(self.parameter_names, self.covariance, self.n_stations,
                               self.coverage_dof, p)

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


def station_regions(parameter_names: tuple[str, ...] | list[str], covariance: np.ndarray,
                    n: int, dof: float | None, p: float = PROBABILITY
                    ) -> list[dict[str, Any]]:
    """p-regions of stations 1..n and the home point from the parameter covariance (see
    :meth:`MultilaterationCalibration.station_regions`)."""
    names = list(parameter_names)
    cov = np.asarray(covariance, float)
    out: list[dict[str, Any]] = []
    for i in [*range(1, n + 1), 0]:
        idx = [j for j, nm in enumerate(names) if int(nm[1:]) == i]
        d = len(idx)
        if d == 0:
            out.append({"station": i, "coordinates": [], "dims": 0, "k": None, "radius": None})
            continue
        k = coverage_factor(p, d, dof)
        r = float(region_radius(cov[np.ix_(idx, idx)], k))
        out.append({"station": i, "coordinates": [names[j] for j in idx], "dims": d, "k": k,
                    "radius": r if np.isfinite(r) else None})
    return out


def result_coverage_fields(parameter_names: tuple[str, ...] | list[str],
                           covariance: np.ndarray, target_covariances: np.ndarray, n: int,
                           coverage: dict[str, Any]) -> dict[str, Any]:
    """The expanded uncertainties a self-calibration result reports (its ``to_dict``):

    ``parameter_expanded_95`` (p,) k_1d sigma per parameter; ``target_expanded_95`` (m, 3)
    k_1d sigma per target coordinate; ``target_radius_95`` (m,) largest semi-axis of each
    target's 95 % ellipsoid (k_3d); ``station_regions_95`` per station (and the home point,
    ``station`` 0) as :func:`station_regions`.  The factors are those of ``coverage``
    (:func:`metrology.adjustment.coverage.coverage_summary`).
    """
    p, dof = coverage["probability"], coverage["dof"]
    k1, k3 = coverage["k_1d"], coverage["k_3d"]
    cov = np.asarray(covariance, float)
    Ct = np.asarray(target_covariances, float)
    sig = np.sqrt(np.clip(np.diag(cov), 0, None)) if cov.size else np.zeros(0)
    tsig = np.sqrt(np.clip(np.diagonal(Ct, axis1=1, axis2=2), 0, None))
    return {"parameter_expanded_95": k1 * sig, "target_expanded_95": k1 * tsig,
            "target_radius_95": region_radius(Ct, k3),
            "station_regions_95": station_regions(parameter_names, cov, n, dof, p)}
