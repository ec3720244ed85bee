"""Multilateration measurement (``multilateration.measure``): points from lengths with a
calibration version.

Runner :func:`run_measure`, checks :func:`measurement_checks`, figures :func:`figures`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from metrology import multilateration as ml
from metrology.errors import DataError
from service.kinds.base import JobContext, JobKind, Outcome
from service.reports import checks as C
from service.reports import figures as F
from service.reports.checks.adjustment import (
    coverage_details,
    global_test_check,
    reference_check,
    rejections_check,
    w_check,
)
from service.reports.checks.common import (
    arr,
    not_applicable,
    num,
)
from service.reports.checks.geometry import geometry_check, pdop_of_points
from service.reports.checks.measurements import (
    calibration_sigma_check,
    calibration_used_check,
    points_solved_check,
    status_convergence_check,
    status_labels,
    u3d_summary,
    worst_points_table,
)
from service.usecases.runners.common import (
    UNITS,
    readings,
    reference_checks,
    wire_fields,
)

_MEASURE_FIELDS = {"lengths": "data.lengths", "sigma": "data.sigma"}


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


def measurement_checks(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
             ) -> tuple[list, list, dict, list]:
    notes: list[str] = []
    tables: list[dict] = []
    cal = ctx.get("calibration")
    status = status_labels(result)
    ok_raw = result.get("ok")
    pts = arr(result.get("points"), 2)
    k = 0 if pts is None else pts.shape[0]
    ok = (np.asarray(ok_raw, bool) if ok_raw is not None else
          np.asarray([x == "ok" for x in status], bool) if status is not None else
          np.isfinite(pts).all(axis=1) if pts is not None else np.zeros(0, bool))
    checks = [calibration_used_check({**(result.get("calibration_version") or {}),
                                 **({"status": cal.get("status")} if cal else {})}),
              points_solved_check(status, ok)]
    checks.append(status_convergence_check(status))
    chi2, dof = arr(result.get("chi2"), 1), arr(result.get("dof"), 1)
    if chi2 is not None and dof is not None:
        m = ok & np.isfinite(chi2) & (dof > 0)
        f = int(dof[m].sum())
        checks.append(global_test_check(float(chi2[m].sum()) / f if f else None, f,
                                        tol["global_test_alpha"]))
    else:
        checks.append(not_applicable("global_test", "the trilateration result carries no "
                                     "per-point chi² / dof (only an rms residual), so no pooled "
                                     "variance test is possible"))
    if result.get("standardised_residuals") is not None:
        checks.append(w_check(result, tol, plots=("histogram",), mask=ok))
    else:
        checks.append(not_applicable("max_standardised_residual", "the trilateration result "
                                     "carries no standardised residuals"))
    if result.get("rejected") is not None:
        checks.append(rejections_check(result, tol, n_obs=result.get("n_observations")))
    else:
        checks.append(not_applicable("outlier_rejections", "trilateration does not reject "
                                     "observations"))
    checks.append(calibration_sigma_check(cal, tol, wmps=False))
    geom = pdop_of_points(result, ctx)
    checks.append(geometry_check(None if geom is None else geom[ok], tol["max_pdop"],
                                  what="PDOP", missing="no PDOP in the result",
                                  extra={"points": "solved points"}))
    checks.append(not_applicable("monte_carlo", "Monte Carlo is not run for measurements; "
                                 "point covariances are propagated linearly"))
    c, t = reference_check(result.get("reference_checks"), tol,
                           "the session carries no reference points")
    checks.append(c)
    if t:
        tables.append(t)
    wp = worst_points_table(result, geom, ok, "PDOP")
    if wp:
        tables.append(wp)
    rms = arr(result.get("rms_residual", result.get("rms")))
    rms_med = (num(np.nanmedian(rms[ok])) if rms is not None and rms.ndim == 1
               and rms.size == ok.size and ok.any() else
               num(rms) if rms is not None and rms.ndim == 0 else None)
    summary = {"n_points": k, "n_ok": int(ok.sum()),
               "n_stations": len(result.get("station_ids") or []),
               "calibration_version": (result.get("calibration_version") or {}).get("number"),
               "median_rms_residual_mm": rms_med,
               "median_pdop": num(np.nanmedian(geom[ok])) if geom is not None and ok.any()
               else None}
    summary.update(u3d_summary(arr(result.get("covariance"), 3), ok,
                               arr(result.get("radius_95"), 1)))
    summary.update(coverage_details(result))
    return checks, tables, summary, notes


def _measure_figs(result: Mapping[str, Any], context: Mapping[str, Any],
                  tol: Mapping[str, Any], notes: list[str]) -> list[F.Figure | None]:
    from service.reports import plots as P

    figs: list[F.Figure | None] = []
    st = C.arr(context.get("stations"), 2)
    ids = list(result.get("station_ids") or context.get("station_ids") or [])
    pts = C.arr(result.get("points"), 2)
    pd = C.arr(result.get("pdop"), 1)
    k = 0 if pts is None else pts.shape[0]
    sel = P.subsample(k)
    refs = result.get("reference_checks") or []
    ref_pts = (pts[[r["index"] for r in refs if isinstance(r.get("index"), int)
                    and r["index"] < k]] if refs and pts is not None else None)
    ref_ids = [r.get("id") or f"#{r.get('index')}" for r in refs]
    if len(sel) < k:
        notes.append(f"scatter plots show {len(sel)} of {k} points (evenly spaced by row); "
                     "histograms and checks use all points")
    if st is not None:
        home = C.arr((context.get("calibration") or {}).get("parameters", {}).get("home"), 1)
        figs.append(F._fig("layout", "Layout: stations and measured points",
                           "Stations of the calibration version used (triangles) and the measured "
                           "points coloured by PDOP; reference points as squares; mm.",
                           lambda: P.plot_layout(st, ids, pts[sel] if pts is not None else None,
                                                 pd[sel] if pd is not None else None, home=home,
                                                 refs=ref_pts, ref_ids=ref_ids,
                                                 point_label="points"), notes,
                           shown=len(sel), total=k))
        lo, hi = F._box(pts, st)
        figs.append(F._fig("pdop_map", "PDOP map",
                           "PDOP in two slices through the centre of the measured points; "
                           f"dashed red: tolerance PDOP ≤ {tol['max_pdop']:g}.",
                           lambda: P.plot_pdop_map(st, lo, hi, zone_threshold=None,
                                                   tolerance=tol["max_pdop"],
                                                   points=pts[sel] if pts is not None else None),
                           notes, shown=len(sel), total=k))
    if pd is not None:
        ok = np.asarray(result.get("ok") or np.isfinite(pd), bool)
        figs.append(F._fig("geometry", "PDOP over the measured points",
                           "PDOP of every solved point (dimensionless); dashed: tolerance.",
                           lambda: P.plot_geometry(pd[ok], limit=tol["max_pdop"],
                                                   title="PDOP over the measured points"), notes))
    return figs


def figures(result: Mapping[str, Any], tol: Mapping[str, Any], context: Mapping[str, Any],
            notes: list[str]) -> list[F.Figure | None]:
    return _measure_figs(result, context, tol, notes)


KIND = JobKind(name="multilateration.measure", family="multilateration",
               title="Multilateration measurement", run=run_measure,
               checks=measurement_checks, figures=figures)
