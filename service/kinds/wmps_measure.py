"""wMPS measurement (``wmps.measure``): weighted positioning of receivers with a calibration
version (static or dynamic weights from reference receivers).

Runner :func:`run_measure`, checks :func:`measurement_checks`, figures :func:`figures`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from metrology import wmps
from metrology.errors import DataError
from service.kinds.base import JobContext, JobKind, Outcome
from service.reports import checks as C
from service.reports import figures as F
from service.reports.checks.adjustment import (
    global_test_check,
    reference_check,
    rejections_check,
    w_check,
)
from service.reports.checks.common import (
    arr,
    check,
    not_applicable,
    num,
)
from service.reports.checks.geometry import geometry_check
from service.reports.checks.measurements import (
    calibration_sigma_check,
    calibration_used_check,
    points_solved_check,
    status_convergence_check,
    u3d_summary,
    worst_points_table,
)
from service.usecases.runners.common import (
    UNITS,
    readings,
    reference_checks,
    wire_fields,
)

_MEASURE_FIELDS = {"theta": "data.receivers[].angles", "sigma": "data.sigma_angle",
                   "references": "data.references", "reference_scans": "data.references",
                   "reference_positions": "data.references[].position",
                   "sigma_growth_per_m": "data.sigma_growth_per_m"}


def _angles(rows, to_rad: float) -> np.ndarray:
    """(k, t, 2) scan angles in rad, NaN = not seen."""
    return readings(rows, to_rad).reshape(len(rows), -1, 2)


_METHODS = {"dynamic-nearest": ("angle-dynamic", "nearest"),
            "dynamic-idw": ("angle-dynamic", "idw"),
            "unweighted": ("angle", "nearest"), "linear": ("linear", "nearest")}


@wire_fields(_MEASURE_FIELDS)
def run_measure(ctx: JobContext) -> Outcome:
    up = ctx.upload
    d, k, a = up.data, up.units.length_to_mm, up.units.angle_to_rad
    c = ctx.calibration
    calib = wmps.WmpsCalibration.from_dict({**c["parameters"], "covariance": c["covariance"]})
    cal_ids = list(calib.transmitter_ids)
    unknown = [t for t in d.transmitter_ids if t not in cal_ids]
    if unknown:
        raise DataError(f"transmitters {unknown} are not in calibration version {c['number']}",
                        field="data.transmitter_ids")
    order = [d.transmitter_ids.index(t) if t in d.transmitter_ids else None for t in cal_ids]

    def reorder(theta: np.ndarray) -> np.ndarray:  # wire column order -> calibration order
        out = np.full((*theta.shape[:-2], len(cal_ids), 2), np.nan)
        for j, src in enumerate(order):
            if src is not None:
                out[..., j, :] = theta[..., src, :]
        return out

    theta = reorder(_angles([r.angles for r in d.receivers], a))
    references = None
    if d.references:
        s_max = max(len(r.scans) for r in d.references)
        scans = np.full((len(d.references), s_max, len(d.transmitter_ids), 2), np.nan)
        for i, r in enumerate(d.references):
            scans[i, :len(r.scans)] = readings(r.scans, a)
        positions = None
        if d.references[0].position is not None:
            positions = np.array([r.position for r in d.references]) * k
        references = wmps.ReferenceField.from_scans(reorder(scans), positions,
                                                    transmitters=calib)
    method, rule = _METHODS[d.weighting]
    sigma = d.sigma_angle * a if d.sigma_angle is not None else None
    res = wmps.position(calib, theta, method=method, weight_rule=rule, sigma=sigma,
                        references=references if method == "angle-dynamic" or sigma is None
                        else None, remove_outliers=d.reject_planes, alpha=d.alpha,
                        sigma_growth_per_m=d.sigma_growth_per_m)
    ids = [r.id for r in d.receivers]
    result = {**res.to_dict(), "transmitter_ids": cal_ids, "receiver_ids": ids, "units": UNITS,
              "weighting": d.weighting,
              "references": ({**references.to_dict(), "ids": [r.id for r in d.references]}
                             if references is not None else None),
              "calibration_version": {"id": c["id"], "number": c["number"]}}
    if d.reference_points:
        result["reference_checks"] = reference_checks(res.positions, res.covariance,
                                                      d.reference_points, k, ids,
                                                      dof=res.coverage_dof)
    ok = res.status == "ok"
    summary = {"points": int(ok.size), "points_ok": int(ok.sum()),
               "calibration_version": result["calibration_version"],
               "weighting": d.weighting, "reject_planes": d.reject_planes,
               "n_planes_rejected": int(res.rejected.sum()),
               "max_geometry": float(np.nanmax(res.geometry[ok])) if ok.any() else None}
    return Outcome(result=result, summary=summary)


def measurement_checks(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
                  ) -> tuple[list, list, dict, list]:
    tables: list[dict] = []
    notes = list(result.get("notes") or [])
    cal = ctx.get("calibration")
    status = result.get("status")
    ok = (np.asarray([s == "ok" for s in status], bool) if status is not None
          else np.zeros(0, bool))
    checks = [calibration_used_check({**(result.get("calibration_version") or {}),
                                 **({"status": cal.get("status")} if cal else {})}),
              points_solved_check(status, ok), status_convergence_check(status)]
    chi2, dof = arr(result.get("chi2"), 1), arr(result.get("dof"), 1)
    if chi2 is not None and dof is not None and chi2.size == ok.size:
        m = ok & np.isfinite(chi2) & (dof > 0)
        f = int(dof[m].sum())
        checks.append(global_test_check(float(chi2[m].sum()) / f if f else None, f,
                                        tol["global_test_alpha"],
                                        plots=["histogram"]))
        checks[-1]["details"]["pooled_over_points"] = int(m.sum())
    else:
        checks.append(not_applicable("global_test", "no per-point chi² in the result"))
    checks.append(w_check(result, tol, plots=("residuals", "histogram"), mask=ok))
    rej = arr(result.get("rejected"))
    used = arr(result.get("weights"))
    n_used = None if used is None else int(np.sum(used > 0) + (0 if rej is None else rej.sum()))
    checks.append(rejections_check({"rejected": None}, tol, n_obs=n_used,
                              count=None if rej is None else int(rej.sum()),
                              unit_label="planes"))
    outl = result.get("outlier")
    if outl is not None:
        n_out = int(np.sum(np.asarray(outl, bool)))
        checks.append(check("outlier_flags", "pass" if n_out == 0 else "warn", value=n_out,
                            comparison="<=", threshold=0,
                            details={"n_points": int(ok.sum())},
                            reason=None if n_out == 0 else
                            f"{n_out} point(s) keep |w| above the critical value (with 4 planes "
                            "the bad plane cannot be identified)"))
    checks.append(calibration_sigma_check(cal, tol, wmps=True))
    geom = arr(result.get("geometry"), 1)
    checks.append(geometry_check(None if geom is None else geom[ok], tol["max_pdop"],
                                  what="geometry figure", missing="no geometry figure in the "
                                  "result", title="Geometry figure (PDOP analogue) over the "
                                  "measured points"))
    checks.append(not_applicable("monte_carlo", "Monte Carlo is not run for measurements; "
                                 "point covariances are propagated linearly"))
    c, t = reference_check(result.get("reference_checks"), tol,
                           "the session carries no reference points")
    checks.append(c)
    if t:
        tables.append(t)
    wt = _weights_table(result)
    if wt:
        tables.append(wt)
    # worst points by geometry
    res2 = {**result, "points": result.get("positions")}
    wp = worst_points_table(res2, geom, ok, "geometry figure")
    if wp:
        tables.append(wp)
    summary = {"n_points": int(ok.size), "n_ok": int(ok.sum()),
               "n_transmitters": len(result.get("transmitter_ids") or []),
               "method": result.get("method"), "weight_rule": result.get("weight_rule"),
               "calibration_version": (result.get("calibration_version") or {}).get("number"),
               "includes_calibration_covariance": result.get("includes_calibration_covariance"),
               "median_geometry": num(np.nanmedian(geom[ok])) if geom is not None and ok.any()
               else None}
    summary.update(u3d_summary(arr(result.get("covariance"), 3), ok))
    return checks, tables, summary, notes


def _weights_table(result: Mapping[str, Any]) -> dict[str, Any] | None:
    refs = result.get("references") or {}
    sig = arr(refs.get("sigma"), 3)
    if sig is None:
        return None
    rids = refs.get("ids") or [f"R{i + 1}" for i in range(sig.shape[0])]
    tids = result.get("transmitter_ids") or [f"T{i + 1}" for i in range(sig.shape[1])]
    pos = arr(refs.get("positions"), 2)
    rows = []
    for r in range(sig.shape[0]):
        for t in range(sig.shape[1]):
            for p in range(2):
                s = num(sig[r, t, p])
                rows.append({"reference": rids[r], "transmitter": tids[t], "plane": p,
                             "x": num(pos[r, 0]) if pos is not None else None,
                             "y": num(pos[r, 1]) if pos is not None else None,
                             "sigma_urad": None if s is None else 1e6 * s,
                             "weight": None if not s else 1.0 / s**2})
    return {"id": "weights", "title": "Dynamic weights per region (reference receivers)",
            "columns": [{"key": "reference", "label": "Reference"},
                        {"key": "x", "label": "x", "unit": "mm"},
                        {"key": "y", "label": "y", "unit": "mm"},
                        {"key": "transmitter", "label": "Transmitter"},
                        {"key": "plane", "label": "Plane"},
                        {"key": "sigma_urad", "label": "σθ", "unit": "µrad"},
                        {"key": "weight", "label": "w = 1/σ²", "unit": "rad⁻²"}],
            "rows": rows, "total_rows": len(rows),
            "note": f"weight rule: {result.get('weight_rule') or 'none'}"}


def _wmps_measure_figs(result: Mapping[str, Any], context: Mapping[str, Any],
                       tol: Mapping[str, Any], notes: list[str]) -> list[F.Figure | None]:
    from service.reports import plots as P

    figs: list[F.Figure | None] = []
    tids = list(result.get("transmitter_ids") or [])
    trs = context.get("transmitters") or ((context.get("calibration") or {})
                                          .get("parameters") or {}).get("transmitters") or []
    cen = F._centres(trs)
    pts = C.arr(result.get("positions"), 2)
    geom = C.arr(result.get("geometry"), 1)
    k = 0 if pts is None else pts.shape[0]
    sel = P.subsample(k)
    if len(sel) < k:
        notes.append(f"scatter plots show {len(sel)} of {k} points (evenly spaced by row); "
                     "histograms and checks use all points")
    refs = result.get("references") or {}
    rpos = C.arr(refs.get("positions"), 2)
    rids = list(refs.get("ids") or [])
    if cen is not None:
        figs.append(F._fig("layout", "Layout: transmitters, references and points",
                           "Transmitter head centres (triangles), reference receivers (squares) "
                           "and measured points coloured by the geometry figure; mm.",
                           lambda: P.plot_layout(cen, tids, pts[sel] if pts is not None else None,
                                                 geom[sel] if geom is not None else None,
                                                 station_label="transmitter",
                                                 point_label="points", refs=rpos, ref_ids=rids,
                                                 value_label="geometry figure"), notes,
                           shown=len(sel), total=k))
    figs += F._angle_residual_figs(result, tids, notes)
    if geom is not None:
        ok = np.isfinite(geom)
        figs.append(F._fig("geometry", "Geometry figure over the measured points",
                           "PDOP analogue sqrt(tr((GᵀG)⁻¹)) of the used plane normals, per "
                           "solved point; dashed: tolerance.",
                           lambda: P.plot_geometry(geom[ok], limit=tol["max_pdop"],
                                                   label="geometry figure",
                                                   title="Geometry figure over the points"),
                           notes))
    sig = C.arr(refs.get("sigma"), 3)
    if sig is not None:
        r, t, _ = sig.shape
        lab = [f"{tids[i] if i < len(tids) else i + 1}/{p}" for i in range(t) for p in (0, 1)]
        counts = F._region_counts(pts, rpos, result.get("status"))
        figs.append(F._fig("weights", "Dynamic weights per region",
                           "Scan-angle scatter σθ of each reference receiver per transmitter "
                           f"plane (µrad); a point measured in a region gets w = 1/σθ² "
                           f"(rule: {result.get('weight_rule') or 'none'}). Points per region "
                           "by nearest reference.",
                           lambda: P.plot_weights(rids or [f"R{i + 1}" for i in range(r)], lab,
                                                  sig.reshape(r, 2 * t), counts), notes))
    elif result.get("weight_rule"):
        notes.append("the result carries no per-reference sigmas: weights-per-region figure "
                     "omitted")
    return figs


def figures(result: Mapping[str, Any], tol: Mapping[str, Any], context: Mapping[str, Any],
            notes: list[str]) -> list[F.Figure | None]:
    return _wmps_measure_figs(result, context, tol, notes)


KIND = JobKind(name="wmps.measure", family="wmps", title="wMPS measurement", run=run_measure,
               checks=measurement_checks, figures=figures)
