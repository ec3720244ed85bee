"""Multilateration self-calibration (``multilateration.selfcal``): the stations' positions
from the lengths to unknown targets; creates a candidate calibration version.

Runner :func:`run_selfcal`, checks :func:`selfcal_checks` (with the gate checks
:func:`selfcal_geometry_check` and :func:`integrity_check`), figures :func:`figures`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from metrology import multilateration as ml
from metrology.errors import ConvergenceError
from service.kinds.base import JobContext, JobKind, Outcome
from service.registry.versions import NewCalibration
from service.reports import checks as C
from service.reports import figures as F
from service.reports.checks.adjustment import (
    convergence_check,
    coverage_details,
    global_test_check,
    mc_check,
    parameter_sigma_check,
    reference_check,
    rejected_table,
    rejections_check,
    w_check,
)
from service.reports.checks.common import (
    arr,
    check,
    compare,
    fmt,
    not_applicable,
    num,
    sigmas_from,
    station_index,
)
from service.reports.checks.geometry import geometry_check, pdop_of
from service.reports.checks.tables import (
    parameter_table,
    stations_table,
)
from service.usecases.runners.common import (
    UNITS,
    content_seed,
    readings,
    wire_fields,
)

_SELFCAL_FIELDS = {"lengths": "data.lengths", "absolute": "data.absolute", "sigma": "data.sigma",
                   "nominal": "data.stations[].nominal", "stations": "data.stations",
                   "home": "data.home"}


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


def selfcal_checks(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
             ) -> tuple[list, list, dict, list]:
    checks: list[dict] = []
    tables: list[dict] = []
    notes: list[str] = []
    checks.append(convergence_check(result))
    gt = result.get("global_test") or {}
    checks.append(global_test_check(result.get("variance_factor", gt.get("variance_factor")),
                                    result.get("dof", gt.get("dof")), tol["global_test_alpha"],
                                    gt, plots=["histogram"]))
    checks.append(w_check(result, tol))
    checks.append(rejections_check(result, tol, n_obs=result.get("n_observations")))
    if result.get("rejected"):
        tables.append(rejected_table(result))
    names = list(result.get("parameter_names") or [])
    sig = sigmas_from(result)
    home = [k for k, n in enumerate(names) if (station_index(n) or (1, 0))[0] == 0]
    extra = {"max_home_sigma": float(np.nanmax(sig[home])) if sig is not None and home
             and sig.size == len(names) else None}
    checks.append(parameter_sigma_check(
        names, sig, tol["max_parameter_sigma"], label="station coordinate",
        selector=lambda n: (station_index(n) or (0, 0))[0] > 0, extra=extra,
        coverage=result.get("coverage")))
    checks.append(selfcal_geometry_check(pdop_of(result, "targets"), tol["max_pdop"]))
    checks.append(integrity_check(result))
    checks.append(mc_check(result, tol, names))
    refs = result.get("reference_checks")
    c, t = reference_check(refs, tol, "a self-calibration session carries no reference points")
    checks.append(c)
    if t:
        tables.append(t)
    tables.insert(0, stations_table(result, sig, names))
    tables.insert(1, parameter_table(names, arr(result.get("parameters"), 1), sig,
                                      result.get("monte_carlo")))
    dt = result.get("datum") or {}
    summary = {"n_stations": len(result.get("stations") or []),
               "n_targets": len(result.get("targets") or []),
               "n_observations": result.get("n_observations"),
               "n_parameters": len(names), "variance_factor": num(result.get("variance_factor")),
               "dof": result.get("dof"), "iterations": result.get("iterations"),
               "datum": dt.get("description") or dt.get("type"),
               "max_standardised_residual": num(result.get("max_standardised_residual")),
               "n_rejected": len(result.get("rejected") or []),
               **coverage_details(result)}
    return checks, tables, summary, notes


def selfcal_geometry_check(values: np.ndarray | None, limit: float) -> dict[str, Any]:
    """Geometry of a self-calibration: the *median* PDOP of its targets against ``limit``.

    The targets of a self-calibration are nuisance parameters: what the check guards is the
    geometry of the target set as a whole (targets clustered near the stations' plane or on
    one side of the network), not single targets. Single targets always include a few
    poorly seen ones: 20 random targets of the paper's layout have a largest PDOP of
    2.7-3.2 (median 2.25), so judging the largest would fail sound calibrations. The
    calibration's own geometry (near-coplanar stations, Table 2) shows in the station
    sigmas (``parameter_sigmas``) and the condition checks of the solver, not in the
    target PDOP, which barely depends on z4. Targets above the limit are counted in the
    details."""
    c = geometry_check(values, limit, what="PDOP", missing="no PDOP and no target "
                       "coordinates in the result", extra={"points": "targets"},
                       title="Geometry of the target set (median target PDOP)")
    if c["status"] in ("pass", "fail"):
        med = c["details"].get("median")
        c2 = compare("geometry", med, limit, what="median target PDOP", plots=c["plots"],
                     details=c["details"], title=c["title"])
        if c2["status"] == "pass" and c["details"].get("n_over"):
            c2["reason"] = (f"{c['details']['n_over']} single target(s) above PDOP "
                            f"{fmt(limit)} (largest {fmt(c['value'])}); the set as a whole "
                            "is well conditioned")
        return c2
    return c


def integrity_check(result: Mapping[str, Any]) -> dict[str, Any]:
    """Whether the solution can be trusted as *the* solution: the engine's flags
    (handedness not decided by the nominal, data snooping stopped at its limit, many
    removals, ...). A flag of severity ``fail`` fails the report, ``warn`` warns."""
    flags = result.get("flags")
    hand = result.get("handedness") or {}
    details = {"handedness_decided": hand.get("decided"),
               "handedness_evidence": num(hand.get("evidence")),
               "n_flags": None if flags is None else len(flags)}
    title = "Solution integrity (handedness, wrong minima, snooping limits)"
    if flags is None:
        return not_applicable("solution_integrity", "the result carries no integrity flags",
                              details=details, title=title)
    bad = [f for f in flags if f.get("severity") == "fail"]
    warn = [f for f in flags if f.get("severity") != "fail"]
    for f in flags:
        details[f"flag.{f.get('code')}"] = f.get("severity")
    if bad or warn:
        text = "; ".join(f"{f.get('code')}: {f.get('message')}" for f in bad + warn)
        return check("solution_integrity", "fail" if bad else "warn", value=len(flags),
                     reason=text, details=details, title=title)
    return check("solution_integrity", "pass", value=0, comparison="<=", threshold=0,
                 details=details, title=title)


def figures(result: Mapping[str, Any], tol: Mapping[str, Any], context: Mapping[str, Any],
            notes: list[str]) -> list[F.Figure | None]:
    """Layout, residuals per station and their histogram, parameter uncertainty and
    correlations, PDOP map and target PDOP, convergence."""
    return (F.network_layout_figs(result, notes) + residual_figs(result, notes)
            + F.network_volume_figs(result, tol, context, notes)
            + F.network_convergence_figs(result, notes))


def residual_figs(result: Mapping[str, Any], notes: list[str]) -> list[F.Figure | None]:
    from service.reports import plots as P

    figs: list[F.Figure | None] = []
    ids = F.network_station_ids(result)
    v, w = C.arr(result.get("residuals"), 2), C.arr(result.get("standardised_residuals"), 2)
    crit = C.num(result.get("critical_value"))
    if v is not None:
        rej = F._rejected_mask(result, v.shape)
        figs.append(F._fig("residuals", "Residuals per station",
                             "Left: residuals v = observed − computed (µm); right: Baarda's "
                             "standardised residuals w with the critical value; × = "
                             "rejected by data snooping.",
                             lambda: P.plot_residuals(v, w, ids, critical=crit,
                                                      rejected=rej), notes))
    if w is not None:
        figs.append(F._fig("histogram", "Distribution of standardised residuals",
                             "Histogram of w with the standard normal density it should "
                             "follow; dashed: critical value.",
                             lambda: P.plot_histogram(w.ravel(), critical=crit), notes))
    return figs


KIND = JobKind(name="multilateration.selfcal", family="multilateration",
               title="Multilateration self-calibration", run=run_selfcal,
               checks=selfcal_checks, figures=figures, creates_version=True)
