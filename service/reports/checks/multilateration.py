"""QA checks of the multilateration job kinds: self-calibration, measurement, layout planning.

Each ``*_checks(result, tol, ctx)`` returns ``(checks, tables, summary, notes)`` for
:func:`service.reports.checks.jobs.build_job_report`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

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
from service.reports.checks.geometry import geometry_check, pdop_values
from service.reports.checks.measurements import (
    calibration_sigma_check,
    calibration_used_check,
    points_solved_check,
    status_convergence_check,
    status_labels,
    u3d_summary,
    worst_points_table,
)
from service.reports.checks.tables import parameter_table, stations_table, values_for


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
    checks.append(selfcal_geometry_check(_pdop_of(result, "targets"), tol["max_pdop"]))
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


def _pdop_of(result: Mapping[str, Any], points_key: str) -> np.ndarray | None:
    p = arr(result.get("pdop"), 1)
    if p is not None:
        return p
    st, pts = arr(result.get("stations"), 2), arr(result.get(points_key), 2)
    if st is None or pts is None:
        return None
    return pdop_values(pts, st)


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
    geom = _pdop_of_points(result, ctx)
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


def _pdop_of_points(result: Mapping[str, Any], ctx: Mapping[str, Any]) -> np.ndarray | None:
    p = arr(result.get("pdop"), 1)
    if p is not None:
        return p
    st = arr(ctx.get("stations"), 2)
    pts = arr(result.get("points"), 2)
    if st is None or pts is None:
        return None
    return pdop_values(pts, st)


def plan_checks(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
          ) -> tuple[list, list, dict, list]:
    why = "a layout plan predicts from nominal geometry; no observations are adjusted"
    notes: list[str] = []
    checks = [not_applicable("convergence", why), not_applicable("global_test", why),
              not_applicable("max_standardised_residual", why),
              not_applicable("outlier_rejections", why)]
    names = list(result.get("parameter_names") or [])
    sig = sigmas_from(result)
    checks.append(parameter_sigma_check(
        names, sig, tol["max_parameter_sigma"], label="predicted station coordinate",
        selector=lambda n: (station_index(n) or (0, 0))[0] > 0))
    zone = result.get("zone") or _zone_from_grid(result.get("pdop_map"),
                                                  num(ctx.get("pdop_threshold")))
    zdet = {"zone_threshold": num(zone.get("threshold")),
            "zone_fraction": num(zone.get("fraction")),
            "sum_of_variances": num(result.get("sum_of_variances"))}
    checks.append(geometry_check(_pdop_of(result, "targets"), tol["max_pdop"], what="PDOP",
                                  title="Geometry (PDOP) over the planned targets",
                                  missing="no PDOP and no targets in the plan",
                                  plots=("geometry", "pdop_map"), extra=zdet))
    checks.append(mc_check(result, tol, names) if result.get("monte_carlo") else
                  not_applicable("monte_carlo", "planning propagates the covariance linearly; "
                                 "no Monte Carlo was requested", comparison="<=",
                                 threshold=tol["mc_ratio_band"]))
    checks.append(not_applicable("reference_points", "a layout plan has no measured points"))
    values = arr(result.get("parameters"), 1)
    if values is None:
        values = values_for(names, result, False)
    tables = [parameter_table(names, values, sig, None,
                               title="Predicted parameter uncertainty (at the nominal layout, "
                                     "datum frame)")]
    tables.append(stations_table({**result, "dead_paths": None}, sig, names))
    if zone:
        lo, hi = arr(zone.get("lower"), 1), arr(zone.get("upper"), 1)
        if not (zone.get("fraction") or 0) > 0:
            notes.append(f"no grid node of the PDOP map has PDOP <= {fmt(zone.get('threshold'))}"
                         ": the optimal measuring zone is empty on this grid")
        elif lo is not None and hi is not None and lo.size == hi.size == 3:
            tables.append({"id": "zone", "title": "Optimal measuring zone (bounding box of "
                           "PDOP ≤ threshold)",
                           "columns": [{"key": "axis", "label": "Axis"},
                                       {"key": "lower", "label": "From", "unit": "mm"},
                                       {"key": "upper", "label": "To", "unit": "mm"}],
                           "rows": [{"axis": ax, "lower": num(lo[i]), "upper": num(hi[i])}
                                    for i, ax in enumerate("xyz")],
                           "total_rows": 3, "note": f"threshold PDOP "
                           f"{fmt(num(zone.get('threshold')))}; "
                           f"{fmt(100 * (num(zone.get('fraction')) or 0))} % of the grid "
                           "inside"})
    summary = {"n_stations": len(result.get("stations") or []),
               "n_targets": len(result.get("targets") or []),
               "sum_of_variances": num(result.get("sum_of_variances")),
               "zone_fraction": num(zone.get("fraction")),
               "pdop_threshold": num(zone.get("threshold"))}
    comparison = result.get("comparison")
    if comparison:
        tables.append(layout_comparison_table(comparison))
        summary["best_layout"] = comparison.get("best")
        notes.append(f"{len(comparison.get('rows') or [])} layouts planned side by side; "
                     f"ranked by {comparison.get('criterion')}: best "
                     f"{comparison.get('best')!r}. The checks above are of the main layout "
                     f"{result.get('layout_name', 'planned')!r}.")
        for r in comparison.get("rows") or []:
            if r.get("status", "ok") != "ok":
                notes.append(f"layout {r.get('name')!r} cannot be self-calibrated "
                             f"({r.get('reason')}): {r.get('message')}")
    return checks, tables, summary, notes


_COMPARISON_COLUMNS = [
    ("name", "Layout", None), ("status", "Status", None), ("n_stations", "Stations", None),
    ("sum_of_variances", "Σσ² (system)", "mm²"), ("max_parameter_sigma", "max σ", "mm"),
    ("target_sigma_rms", "target σ₃D RMS", "mm"), ("target_sigma_max", "target σ₃D max", "mm"),
    ("target_pdop_max", "target PDOP max", None),
    ("volume_pdop_median", "volume PDOP median", None),
    ("zone_percent", "volume in zone", "%"), ("condition_number", "cond", None)]


def _comparison_cell(row: Mapping[str, Any], key: str) -> Any:
    if key == "name":
        return row.get("name")
    if key == "status":
        st = row.get("status", "ok")
        return st if st == "ok" else f"{st}: {row.get('reason')}"
    if key == "zone_percent":
        f = num(row.get("zone_fraction"))
        return None if f is None else 100.0 * f
    return num(row.get(key))


def layout_comparison_table(comparison: Mapping[str, Any]) -> dict[str, Any]:
    """The side-by-side table of a plan with alternatives (ranked rows first, then the
    layouts that cannot be self-calibrated)."""
    rows = list(comparison.get("rows") or [])
    rank = {name: k for k, name in enumerate(comparison.get("ranking") or [])}
    rows.sort(key=lambda r: rank.get(r.get("name"), len(rank)))
    return {"id": "layout_comparison",
            "title": "Layouts side by side (same targets, noise and working volume)",
            "columns": [{"key": k, "label": lab, **({"unit": u} if u else {})}
                        for k, lab, u in _COMPARISON_COLUMNS],
            "rows": [{k: _comparison_cell(r, k) for k, _l, _u in _COMPARISON_COLUMNS}
                     for r in rows],
            "total_rows": len(rows),
            "note": f"best first, ranked by {comparison.get('criterion')}; 'volume in zone' = "
                    f"share of the working-volume grid with PDOP <= "
                    f"{fmt(num(comparison.get('pdop_threshold')))}, every layout on the same "
                    "grid points"}


def _zone_from_grid(grid: Mapping[str, Any] | None, threshold: float | None
                    ) -> dict[str, Any]:
    """Optimal measuring zone (grid nodes with PDOP <= threshold) from a PDOP grid dict
    {x, y, z, values} mm; {} if either is missing."""
    if not grid or threshold is None:
        return {}
    v = arr(grid.get("values"), 3)
    axes = [arr(grid.get(a), 1) for a in "xyz"]
    if v is None or any(a is None for a in axes):
        return {}
    mask = np.isfinite(v) & (v <= threshold)
    lo, hi = [None] * 3, [None] * 3
    if mask.any():
        for ax in range(3):
            other = tuple(k for k in range(3) if k != ax)
            hit = mask.any(axis=other)
            lo[ax], hi[ax] = float(axes[ax][hit].min()), float(axes[ax][hit].max())
    return {"threshold": threshold, "fraction": float(mask.mean()), "lower": lo, "upper": hi,
            "source": "computed by the report from the engine's PDOP grid"}

