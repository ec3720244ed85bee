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


@dataclass(frozen=True, eq=False)
class LayoutComparison:
    """Planned layouts evaluated side by side with the same targets, noise and volume.

    ``plans`` one :class:`PlanningResult` per layout (each in its own datum frame; None
    for a degenerate layout); ``rows`` per layout the comparable figures (see
    :func:`compare_layouts`); ``criterion`` the figure the ``ranking`` (names of the
    layouts that can be self-calibrated, best first) is by.
    """

    names: tuple[str, ...]
    plans: tuple[PlanningResult | None, ...]
    rows: tuple[dict[str, Any], ...]
    criterion: str
    ranking: tuple[str, ...]
    pdop_threshold: float

    @property
    def best(self) -> str:
        return self.ranking[0]

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"rows": list(self.rows), "criterion": self.criterion,
                         "ranking": list(self.ranking), "best": self.best,
                         "pdop_threshold": self.pdop_threshold})


def compare_layouts(layouts: list[np.ndarray], targets: np.ndarray, sigma: float, *,
                    names: list[str] | None = None, homes: list[np.ndarray | None] | None = None,
                    datum: str = "321", absolute_sigma: float | None = None,
                    volume: tuple[np.ndarray, np.ndarray] | None = None,
                    grid_shape: tuple[int, int, int] | None = (11, 11, 11),
                    pdop_threshold: float = 1.5275) -> LayoutComparison:
    """Plan several layouts (each (n_k, 3), mm, one common input frame) for one target plan.

    Every layout gets its :func:`plan_layout` (predicted covariance in its datum) and the
    figures that compare across layouts, all computed in the *input* frame so that every
    layout is judged on the same physical points: ``sum_of_variances`` (mm^2, the paper's
    Table 2 figure), ``max_parameter_sigma`` (mm), ``target_sigma_rms`` / ``_max`` (3-D,
    sqrt(trace Q_tt), mm), the targets' PDOP (median, max), and over the working volume
    (``volume``, default the targets' bounding box, ``grid_shape`` samples per axis) the
    median PDOP and ``zone_fraction``, the share of grid nodes with PDOP <= threshold
    (NaN for both with ``grid_shape=None``).

    Ranking: by ``sum_of_variances`` when all layouts have the same number of stations
    (the same parameters), otherwise by ``target_sigma_rms`` (sums of variances over
    different parameter sets do not compare). A layout that cannot be self-calibrated
    (coplanar, singular) is kept as a row with ``status`` "degenerate", its ``reason`` and
    ``message``, and left out of the ranking; GeometryError (field ``layouts``) only if no
    layout can be. Bad inputs raise DataError naming ``layouts[k]``.
    """
    if not layouts:
        raise DataError("no layouts to compare", field="layouts")
    names = list(names) if names is not None else [f"layout {k + 1}" for k in
                                                   range(len(layouts))]
    if len(names) != len(layouts) or len(set(names)) != len(names):
        raise DataError("layout names must be unique, one per layout", field="names")
    homes = list(homes) if homes is not None else [None] * len(layouts)
    T = np.asarray(targets, float)
    box = volume if volume is not None else (T.min(axis=0), T.max(axis=0))
    lo, hi = (np.asarray(v, float) for v in box)
    plans: list[PlanningResult | None] = []
    rows: list[dict[str, Any]] = []
    for k, (S, H) in enumerate(zip(layouts, homes, strict=True)):
        try:
            pl = plan_layout(S, T, sigma, datum=datum, home=H, absolute_sigma=absolute_sigma,
                             volume=volume, grid_shape=grid_shape)
        except GeometryError as exc:
            rows.append({"name": names[k], "n_stations": int(np.asarray(S).shape[0]),
                         "status": "degenerate", "reason": exc.reason,
                         "message": exc.message})
            plans.append(None)
            continue
        except DataError as exc:
            exc.field = f"layouts[{k}]" + (f".{exc.field}" if exc.field else "")
            raise
        vol = (pdop_grid(np.asarray(S, float), box=(lo, hi), shape=grid_shape).values
               if grid_shape is not None else np.full(1, np.nan))
        fin = np.isfinite(vol)
        tsig = np.sqrt(np.sum(pl.target_sigmas ** 2, axis=1))
        rows.append({
            "name": names[k], "n_stations": int(np.asarray(S).shape[0]), "status": "ok",
            "dof": pl.dof,
            "sum_of_variances": pl.sum_of_variances,
            "max_parameter_sigma": float(pl.parameter_sigmas.max()),
            "target_sigma_rms": float(np.sqrt(np.mean(tsig ** 2))),
            "target_sigma_max": float(tsig.max()),
            "target_pdop_median": float(np.median(pl.target_pdop)),
            "target_pdop_max": float(np.max(pl.target_pdop)),
            "volume_pdop_median": float(np.median(vol[fin])) if fin.any() else float("nan"),
            "zone_fraction": float(np.mean(vol <= pdop_threshold)) if fin.any() else
            float("nan"),
            "condition_number": pl.condition_number,
        })
        plans.append(pl)
    good = [k for k, r in enumerate(rows) if r["status"] == "ok"]
    if not good:
        raise GeometryError("none of the layouts can be self-calibrated: " + "; ".join(
            f"{r['name']}: {r['message']}" for r in rows), field="layouts",
            reason="degenerate_layouts")
    same_n = len({rows[k]["n_stations"] for k in good}) == 1
    criterion = "sum_of_variances" if same_n else "target_sigma_rms"
    order = sorted(good, key=lambda k: rows[k][criterion])
    return LayoutComparison(tuple(names), tuple(plans), tuple(rows), criterion,
                            tuple(names[k] for k in order), float(pdop_threshold))
