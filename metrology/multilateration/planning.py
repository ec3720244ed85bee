"""Layout planning: predicted self-calibration uncertainty and PDOP map, without data.

The covariance a planned layout and target plan will give is the linearised
sigma^2 (J^T W J)^-1 at the nominal truth (no noise, no iteration): what an infinitely
repeated simulation would show for small noise.  Compare two layouts by
``sum_of_variances`` (the paper's sigma^2 of Table 2) or by the parameter sigmas.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from metrology._json import jsonable
from metrology.adjustment.schur import (
    condition_number,
    normal_blocks,
    reduce_normal,
    schur_covariance,
)
from metrology.errors import DataError, GeometryError
from metrology.multilateration.dop import PdopGrid, pdop, pdop_grid
from metrology.multilateration.model import (
    Model,
    frame_321,
    free_columns,
    inner_constraints,
    pack,
    parameter_names,
)


@dataclass(frozen=True, eq=False)
class PlanningResult:
    """Predicted uncertainty of a planned layout (mm, mm^2).

    covariance (p, p) of the system parameters named ``parameter_names`` in the datum
    frame; parameter_sigmas (p,); sum_of_variances = trace (mm^2); target_sigmas (m, 3);
    target_pdop (m,); condition_number of the scaled reduced normal matrix; dof = n m - 3m
    - p; pdop_map over the working volume (None if not requested); stations, home and
    targets in the datum frame.
    """

    parameter_names: tuple[str, ...]
    covariance: np.ndarray
    parameter_sigmas: np.ndarray
    sum_of_variances: float
    target_sigmas: np.ndarray
    target_pdop: np.ndarray
    condition_number: float
    dof: int
    datum: str
    stations: np.ndarray
    home: np.ndarray
    targets: np.ndarray
    pdop_map: PdopGrid | None

    def to_dict(self) -> dict[str, Any]:
        return jsonable({
            "parameter_names": list(self.parameter_names), "covariance": self.covariance,
            "parameter_sigmas": self.parameter_sigmas,
            "sum_of_variances": self.sum_of_variances, "target_sigmas": self.target_sigmas,
            "target_pdop": self.target_pdop, "condition_number": self.condition_number,
            "dof": self.dof, "datum": self.datum, "stations": self.stations,
            "home": self.home, "targets": self.targets,
            "pdop_map": None if self.pdop_map is None else self.pdop_map.to_dict()})


def plan_layout(stations: np.ndarray, targets: np.ndarray, sigma: float | np.ndarray, *,
                datum: str = "321", home: np.ndarray | None = None,
                absolute_sigma: float | None = None,
                volume: tuple[np.ndarray, np.ndarray] | None = None,
                grid_shape: tuple[int, int, int] = (11, 11, 11)) -> PlanningResult:
    """Predict the self-calibration covariance of a planned layout and target plan.

    Parameters
    ----------
    stations : (n, 3) planned station positions (mm, any frame; moved to the 321 frame
        for datum "321").
    targets : (m, 3) planned target positions (mm, same frame).
    sigma : length sigma (mm), scalar or (n,).
    datum : "321" or "free" (inner constraints on the stations, frame of the input).
    home : (3,) planned home point (default: the centroid of the targets).
    absolute_sigma : if given, ADM distances with this sigma are planned as well.
    volume : (lo (3,), hi (3,)) working volume for the PDOP map (default: the targets'
        bounding box); ``grid_shape`` samples per axis.
    """
    S = np.asarray(stations, float)
    T = np.asarray(targets, float)
    if S.ndim != 2 or S.shape[1] != 3 or S.shape[0] < 4:
        raise GeometryError(f"need (n >= 4, 3) stations, got {S.shape}", field="stations",
                            reason="too_few_stations")
    if T.ndim != 2 or T.shape[1] != 3:
        raise DataError(f"targets must be (m, 3), got {T.shape}", field="targets")
    n, m = S.shape[0], T.shape[0]
    H = T.mean(axis=0) if home is None else np.asarray(home, float).reshape(3)
    if datum == "321":
        R, t = frame_321(S)
        S, H, T = ((X - t) @ R.T for X in (S, H, T))
    elif datum != "free":
        raise DataError(f"unknown datum {datum!r}", field="datum")
    has_abs = absolute_sigma is not None
    K = 2 * n if has_abs else n
    sig = np.broadcast_to(np.asarray(sigma, float), (n,))
    sg = np.concatenate([sig, np.full(n, absolute_sigma)]) if has_abs else sig
    w = np.broadcast_to(1.0 / sg ** 2, (m, K)).copy()
    cols = free_columns(n, datum)
    p = len(cols)
    dof = m * K - 3 * m - p
    if dof < 0:
        raise DataError(f"under-determined plan: {m * K} readings for {3 * m + p} unknowns",
                        field="targets", reason="under_determined")
    model = Model(np.zeros((m, K)), n, has_abs, np.zeros(3 * n + 3), cols)
    q = pack(S, H)
    _r, Jt, Js = model(q[cols], T)
    Nred, *_ = reduce_normal(normal_blocks(np.zeros((m, K)), w, Jt, Js))
    constraints = inner_constraints(S) if datum == "free" else None
    if datum == "321":
        cond = condition_number(Nred)
        if not cond < 1e14:
            raise GeometryError(f"layout cannot be self-calibrated: normal matrix singular "
                                f"(condition number {cond:.3g}); stations coplanar?",
                                field="stations", reason="ill_conditioned")
    else:
        G = constraints
        cond = condition_number(Nred + G @ G.T * np.mean(np.diag(Nred)))
    cov = schur_covariance(Jt, Js, w, constraints)
    sig_p = np.sqrt(np.clip(np.diag(cov.Qss), 0, None))
    tsig = np.sqrt(np.clip(np.diagonal(cov.Qtt, axis1=1, axis2=2), 0, None))
    grid = None
    if grid_shape is not None:
        box = volume if volume is not None else (T.min(axis=0), T.max(axis=0))
        if datum == "321" and volume is not None:
            corners = np.asarray(box, float)
            box = ((corners[0] - t) @ R.T, (corners[1] - t) @ R.T)
            box = (np.minimum(*box), np.maximum(*box))
        grid = pdop_grid(S, box=box, shape=grid_shape)
    return PlanningResult(tuple(parameter_names(n, datum)), cov.Qss, sig_p,
                          float(np.trace(cov.Qss)), tsig, pdop(T, S), float(cond), int(dof),
                          datum, S, H, T, grid)
