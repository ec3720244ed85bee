"""Multilateration job runners: self-calibration, measurement, layout planning."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from metrology import multilateration as ml
from metrology.errors import ConvergenceError, DataError, GeometryError, MetrologyError
from schemas.sessions import MultilaterationPlanData
from service.registry.versions import NewCalibration
from service.usecases.compute import JobContext, Outcome
from service.usecases.runners.common import (
    content_seed,
    readings,
    reference_checks,
    wire_fields,
)

UNITS = {"length": "mm", "angle": "rad"}
_SELFCAL_FIELDS = {"lengths": "data.lengths", "absolute": "data.absolute", "sigma": "data.sigma",
                   "nominal": "data.stations[].nominal", "stations": "data.stations",
                   "home": "data.home"}
_MEASURE_FIELDS = {"lengths": "data.lengths", "sigma": "data.sigma"}
_PLAN_FIELDS = {"stations": "data.stations[].nominal", "targets": "data.targets",
                "sigma": "data.sigma", "volume": "data.volume"}


@wire_fields(_SELFCAL_FIELDS)
def run_selfcal(ctx: JobContext) -> Outcome:
    up = ctx.upload
    d, k = up.data, up.units.length_to_mm
    ids = [s.id for s in d.stations]
    lengths = readings(d.lengths, k)
    absolute = readings(d.absolute, k) if d.absolute is not None else None
    sigma = np.array([(s.sigma or d.sigma) * k for s in d.stations])
    nominal = None
    if all(s.nominal is not None for s in d.stations):
        nominal = np.array([s.nominal for s in d.stations], float) * k
    o = d.options
    options = ml.SelfCalOptions(datum=o.datum, robust=o.robust, reject_outliers=o.reject_outliers,
                             alpha=o.alpha, monte_carlo_trials=o.monte_carlo_trials,
                             max_iterations=o.max_iterations,
                             seed=content_seed(ctx.session["sha256"], o.seed),
                             nominal_sigma=o.nominal_sigma * k,
                             home_sigma=None if o.home_sigma is None else o.home_sigma * k,
                             out_of_plane_sign=o.out_of_plane_sign)
    home = np.array(d.home, float) * k if d.home is not None else None
    res = ml.self_calibrate(lengths, sigma, absolute=absolute, nominal=nominal, home=home,
                            options=options)
    result = {**res.to_dict(), "station_ids": ids, "units": UNITS}
    if not res.converged:
        raise ConvergenceError(f"self-calibration did not converge: {res.message}",
                               field="data.lengths")
    calib = res.calibration.to_dict()
    covariance = np.asarray(calib.pop("covariance"), float)
    calib["station_ids"] = ids
    gt = result["global_test"]
    stats = {"max_standardised_residual": result.get("max_standardised_residual"),
             "n_rejected": len(result.get("rejected") or []),
             "n_observations": result.get("n_observations"),
             "global_test_passed": gt["passed"]}
    new = NewCalibration(
        kind="multilateration.selfcal", parameters=calib, parameter_names=calib["parameter_names"],
        covariance=covariance, datum=calib["datum"], variance_factor=result["variance_factor"],
        dof=result["dof"], residual_stats=stats,
        solver={"name": "metrology.multilateration.self_calibrate",
                "settings": {**o.model_dump(), "seed": options.seed},
                "sigma_mm": sigma.tolist()},
    )
    summary = {"converged": True, "variance_factor": result["variance_factor"],
               "dof": result["dof"], "global_test_passed": gt["passed"], **stats,
               "iterations": result["iterations"]}
    return Outcome(result=result, summary=summary, calibration=new)


def _calibration(ctx: JobContext) -> ml.MultilaterationCalibration:
    c = ctx.calibration
    return ml.MultilaterationCalibration.from_dict({**c["parameters"],
                                                 "covariance": c["covariance"]})


@wire_fields(_MEASURE_FIELDS)
def run_measure(ctx: JobContext) -> Outcome:
    up = ctx.upload
    d, k = up.data, up.units.length_to_mm
    calib = _calibration(ctx)
    cal_ids = ctx.calibration["parameters"]["station_ids"]
    unknown = [s for s in d.station_ids if s not in cal_ids]
    if unknown:
        raise DataError(f"stations {unknown} are not in calibration version "
                        f"{ctx.calibration['number']}", field="data.station_ids")
    lengths_in = readings(d.lengths, k)
    lengths = np.full((lengths_in.shape[0], len(cal_ids)), np.nan)
    for col, sid in enumerate(d.station_ids):
        lengths[:, cal_ids.index(sid)] = lengths_in[:, col]
    res = ml.trilaterate(calib, lengths, d.sigma * k)
    result = {**res.to_dict(), "station_ids": cal_ids, "point_ids": d.point_ids, "units": UNITS,
              "calibration_version": {"id": ctx.calibration["id"],
                                      "number": ctx.calibration["number"]}}
    if d.reference_points:
        result["reference_checks"] = reference_checks(res.points, res.covariance,
                                                      d.reference_points, k, d.point_ids,
                                                      dof=res.coverage_dof,
                                                      dof_axes=res.coverage_dof_axes)
    ok = np.asarray(res.ok, bool)
    summary = {"points": int(ok.size), "points_ok": int(ok.sum()),
               "calibration_version": result["calibration_version"],
               "max_pdop": float(np.nanmax(np.where(ok, res.pdop, np.nan))) if ok.any() else None}
    return Outcome(result=result, summary=summary)


@wire_fields(_PLAN_FIELDS)
def run_plan(ctx: JobContext) -> Outcome:
    up = ctx.upload
    d, k = up.data, up.units.length_to_mm
    stations = np.array([s.nominal for s in d.stations], float) * k
    targets = np.array(d.targets, float) * k
    volume, shape = None, (11, 11, 11)
    if d.volume is not None:
        lo, hi = np.array(d.volume.min) * k, np.array(d.volume.max) * k
        volume = (lo, hi)
        shape = tuple(int(n) for n in np.floor((hi - lo) / (d.volume.step * k)) + 1)
    home = np.array(d.home, float) * k if d.home is not None else None
    abs_sigma = d.absolute_sigma * k if d.absolute_sigma is not None else None

    def plan_main() -> ml.PlanningResult:
        # a main layout that cannot be planned fails the job, naming data.stations
        return ml.plan_layout(stations, targets, d.sigma * k, datum=d.datum, home=home,
                              absolute_sigma=abs_sigma, volume=volume, grid_shape=shape)

    cmp = _compare(d, k, stations, home, targets, abs_sigma, volume, shape, plan_main) \
        if d.alternatives else None
    res = cmp.plans[0] if cmp is not None else plan_main()
    assert res is not None
    result = {**res.to_dict(), "station_ids": [s.id for s in d.stations], "units": UNITS,
              "pdop_threshold": d.pdop_threshold, "layout_name": d.layout_name}
    summary = {"sum_of_variances": result.get("sum_of_variances"),
               "max_parameter_sigma": max(result.get("parameter_sigmas") or [0.0])}
    if cmp is not None:
        result["alternatives"] = [
            {"name": a.name, "station_ids": [s.id for s in a.stations],
             **({"status": "ok", **pl.to_dict()} if pl is not None else
                {key: row[key] for key in ("status", "reason", "message")})}
            for a, pl, row in zip(d.alternatives, cmp.plans[1:], cmp.rows[1:], strict=True)]
        result["comparison"] = cmp.to_dict()
        summary["best_layout"] = cmp.best
    return Outcome(result=result, summary=summary)


def _compare(d: MultilaterationPlanData, k: float, stations: np.ndarray,
             home: np.ndarray | None, targets: np.ndarray, abs_sigma: float | None,
             volume: tuple[np.ndarray, np.ndarray] | None, shape: tuple[int, int, int],
             plan_main: Callable[[], ml.PlanningResult]) -> ml.LayoutComparison:
    """The main layout and the upload's alternatives side by side (a degenerate
    alternative is a row of the comparison); an input error names the upload's field. If
    the main layout cannot be planned, ``plan_main`` is called to raise its own error (the
    same as without alternatives)."""
    lays = [stations] + [np.array([s.nominal for s in a.stations], float) * k
                         for a in d.alternatives]
    homes = [home] + [np.array(a.home, float) * k if a.home is not None else None
                      for a in d.alternatives]
    try:
        cmp = ml.compare_layouts(lays, targets, d.sigma * k,
                                 names=[d.layout_name] + [a.name for a in d.alternatives],
                                 homes=homes, datum=d.datum, absolute_sigma=abs_sigma,
                                 volume=volume, grid_shape=shape,
                                 pdop_threshold=d.pdop_threshold)
    except GeometryError as exc:
        if exc.field == "layouts":  # no layout can be planned, the main one neither
            plan_main()
        raise
    except MetrologyError as exc:
        head, _, rest = (exc.field or "").partition("].")
        if head.startswith("layouts["):
            j = int(head[len("layouts["):])
            if rest in ("", "stations"):  # the layout itself
                exc.field = ("data.stations[].nominal" if j == 0 else
                             f"data.alternatives[{j - 1}].stations[].nominal")
            else:  # a shared input (targets, datum)
                exc.field = f"data.{rest}"
        raise
    if cmp.plans[0] is None:
        plan_main()
    return cmp


RUNNERS = {"multilateration.selfcal": run_selfcal, "multilateration.measure": run_measure,
           "multilateration.plan": run_plan}
