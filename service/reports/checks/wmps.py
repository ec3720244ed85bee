"""QA checks of the wMPS job kinds: orientation (transmitter calibration) and measurement.

Each ``*_checks(result, tol, ctx)`` returns ``(checks, tables, summary, notes)`` for
:func:`service.reports.checks.jobs.build_job_report`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from service.reports.checks.adjustment import (
    convergence_check,
    global_test_check,
    mc_check,
    parameter_sigma_check,
    reference_check,
    rejected_table,
    rejections_check,
    w_check,
)
from service.reports.checks.common import arr, check, not_applicable, num, sigmas_from
from service.reports.checks.geometry import geometry_check
from service.reports.checks.measurements import (
    calibration_sigma_check,
    calibration_used_check,
    points_solved_check,
    status_convergence_check,
    u3d_summary,
    worst_points_table,
)
from service.reports.checks.tables import parameter_table, transmitters_table


def orientation_checks(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
                      ) -> tuple[list, list, dict, list]:
    tables: list[dict] = []
    checks = [convergence_check(result)]
    gt = result.get("global_test") or {}
    checks.append(global_test_check(result.get("variance_factor", gt.get("variance_factor")),
                                    result.get("dof", gt.get("dof")), tol["global_test_alpha"],
                                    gt, plots=["histogram"]))
    checks.append(w_check(result, tol))
    checks.append(rejections_check(result, tol, n_obs=result.get("n_observations")))
    if result.get("rejected"):
        tables.append(rejected_table(result))
    cal = result.get("calibration") or result
    names = list(cal.get("parameter_names") or result.get("parameter_names") or [])
    cov = arr(cal.get("covariance", result.get("covariance")), 2)
    sig = sigmas_from({"covariance": cov, "parameter_sigmas": result.get("parameter_sigmas")})
    rot = [k for k, n in enumerate(names) if ".rot_" in n]
    extra = {"max_rotation_sigma_urad": float(1e6 * np.nanmax(sig[rot])) if sig is not None
             and rot and sig.size == len(names) else None}
    checks.append(parameter_sigma_check(names, sig, tol["max_parameter_sigma"],
                                         label="transmitter translation",
                                         selector=lambda n: ".T_" in n, extra=extra))
    g = arr(result.get("geometry"), 1)
    checks.append(geometry_check(g, tol["max_pdop"], what="geometry figure",
                                  title="Geometry figure over the receivers",
                                  missing="the orientation result carries no per-receiver "
                                  "geometry figure"))
    checks.append(mc_check(result, tol, names))
    c, t = reference_check(result.get("reference_checks") or result.get("control_checks"), tol,
                           "no independent reference points in the session (control points "
                           "enter the adjustment and are judged by its residuals)")
    checks.append(c)
    if t:
        tables.append(t)
    ids = list(cal.get("transmitter_ids") or result.get("transmitter_ids") or [])
    trs = cal.get("transmitters") or result.get("transmitters") or []
    tables.insert(0, transmitters_table(trs, ids, cov,
                                        "Transmitter poses (centre in the global frame)",
                                        "centre = −Rᵀ T; σ from the pose covariance."))
    tables.insert(1, parameter_table(names, arr(result.get("parameters"), 1), sig,
                                      result.get("monte_carlo"), title="Pose parameters",
                                      unit_of=lambda n: "rad" if ".rot_" in n else "mm"))
    summary = {"n_transmitters": len(trs), "n_receivers": result.get("n_receivers"),
               "n_observations": result.get("n_observations"),
               "variance_factor": num(result.get("variance_factor")),
               "dof": result.get("dof"), "iterations": result.get("iterations"),
               "datum": cal.get("datum") if isinstance(cal.get("datum"), str)
               else (cal.get("datum") or {}).get("description")}
    return checks, tables, summary, []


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



def import_checks(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
                  ) -> tuple[list, list, dict, list]:
    """Imported transmitter poses (``wmps.import``): nothing is adjusted here, so only the
    stated uncertainties can be judged; the review of the version decides the rest."""
    cal = result.get("calibration") or {}
    src = result.get("source") or {}
    why = (f"poses imported from {src.get('vendor', '?')} (certificate "
           f"{src.get('certificate_id', '?')}); nothing is adjusted")
    checks = [not_applicable("convergence", why),
              not_applicable("global_test", f"{why}: no residuals"),
              not_applicable("max_standardised_residual", f"{why}: no residuals"),
              not_applicable("outlier_rejections", f"{why}: no observations")]
    names = list(cal.get("parameter_names") or [])
    cov = arr(cal.get("covariance"), 2)
    sig = sigmas_from({"covariance": cov, "parameter_sigmas": result.get("parameter_sigmas")})
    missing = list(result.get("transmitters_without_covariance") or [])
    if not result.get("covariance_given"):
        checks.append(check("parameter_sigmas", "warn", value=None, comparison="<=",
                            threshold=tol["max_parameter_sigma"], unit="mm",
                            reason="no covariance was imported: measurements with this "
                            "version carry no calibration uncertainty"))
    else:
        checks.append(parameter_sigma_check(names, sig, tol["max_parameter_sigma"],
                                             label="transmitter translation",
                                             selector=lambda n: ".T_" in n))
        if missing:
            checks[-1]["status"] = "warn" if checks[-1]["status"] == "pass" else \
                checks[-1]["status"]
            checks[-1]["reason"] = (f"no covariance for {', '.join(missing)}: "
                                    "their calibration uncertainty is not carried")
    checks.append(not_applicable("geometry", f"{why}: no receivers"))
    checks.append(not_applicable("monte_carlo", why))
    checks.append(not_applicable("reference_points", "an import has no reference points; "
                                 "check the version with a wmps.measure session"))
    ids = list(cal.get("transmitter_ids") or result.get("transmitter_ids") or [])
    trs = cal.get("transmitters") or []
    tables = [transmitters_table(trs, ids, cov, "Imported transmitter poses (centre in the "
                                 "global frame)", "centre = −Rᵀ T; σ from the imported "
                                 "covariance."),
              parameter_table(names, arr(result.get("parameters"), 1), sig, None,
                              title="Pose parameters",
                              unit_of=lambda n: "rad" if ".rot_" in n else "mm")]
    summary = {"n_transmitters": len(trs), "source_vendor": src.get("vendor"),
               "source_certificate_id": src.get("certificate_id"),
               "covariance_given": result.get("covariance_given"),
               "covariance_dof": result.get("covariance_dof"),
               "datum": cal.get("datum")}
    return checks, tables, summary, list(result.get("notes") or [])
