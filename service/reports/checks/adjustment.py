"""Checks of a least-squares adjustment, shared by the job kinds and calibration versions.

Convergence, the global (variance-factor) test, the largest standardised residual, data-snooping
rejections (and their table), parameter sigmas, Monte Carlo vs linearised sigmas, and the
E_n comparison at reference points.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats

from service.reports.checks.common import (
    arr,
    check,
    compare,
    fmt,
    not_applicable,
    num,
)


def convergence_check(result: Mapping[str, Any]) -> dict[str, Any]:
    conv = result.get("converged")
    iters = result.get("iterations")
    hist = result.get("convergence") or []
    details = {"iterations": iters, "termination": result.get("termination"),
               "message": result.get("message")}
    if hist:
        details["final_cost"] = num(hist[-1].get("cost")) if isinstance(hist[-1], dict) else None
    plots = ["convergence"] if hist else []
    if conv is None:
        return not_applicable("convergence", "the result does not state whether the solver "
                              "converged", details=details, plots=plots)
    return check("convergence", "pass" if conv else "fail", value=bool(conv),
                 comparison="is_true", details=details, plots=plots,
                 reason=None if conv else f"solver stopped: {result.get('message')}")


def global_test_check(vf: Any, dof: Any, alpha: float, engine: Mapping[str, Any] | None = None,
                      plots: Sequence[str] = ()) -> dict[str, Any]:
    """Two-sided chi² test of s0² (dimensionless) at the network's alpha:
    chi²(alpha/2, dof)/dof <= s0² <= chi²(1 - alpha/2, dof)/dof."""
    s0 = num(vf)
    f = int(dof) if isinstance(dof, int | float) and dof is not None and num(dof) else 0
    details: dict[str, Any] = {"dof": f, "alpha": alpha}
    if engine:
        details.update({"statistic": num(engine.get("statistic")),
                        "engine_alpha": num(engine.get("alpha")),
                        "engine_passed": engine.get("passed")})
    if s0 is None:
        return not_applicable("global_test", "no variance factor in the result",
                              details=details, plots=plots)
    if f <= 0:
        return not_applicable("global_test", f"no redundancy (dof = {f}): the variance factor "
                              "cannot be tested", value=s0, details=details, plots=plots)
    lo = float(stats.chi2.ppf(alpha / 2, f)) / f
    hi = float(stats.chi2.ppf(1 - alpha / 2, f)) / f
    ok = lo <= s0 <= hi
    reason = None
    if not ok:
        reason = (f"s0² = {fmt(s0)} outside [{fmt(lo)}, {fmt(hi)}]: the a-priori sigmas "
                  + ("are too optimistic, or the data hold blunders" if s0 > hi
                     else "are too pessimistic"))
    return check("global_test", "pass" if ok else "fail", value=s0, comparison="within",
                 lower=lo, upper=hi, reason=reason, details=details, plots=plots)


def w_check(result: Mapping[str, Any], tol: Mapping[str, Any], *,
             key: str = "standardised_residuals", plots: Sequence[str] = ("residuals",
                                                                        "histogram"),
             mask: np.ndarray | None = None) -> dict[str, Any]:
    crit = num(result.get("critical_value"))
    thr = tol.get("max_standardised_residual") or crit
    source = "tolerance" if tol.get("max_standardised_residual") else "Baarda critical value"
    w = arr(result.get(key))
    mx = num(result.get("max_standardised_residual"))
    n_tested = None
    if w is not None:
        if mask is not None:
            w = np.where(mask.reshape(mask.shape + (1,) * (w.ndim - mask.ndim)), w, np.nan)
        n_tested = int(np.isfinite(w).sum())
        if mx is None and n_tested:
            mx = float(np.nanmax(np.abs(w)))
    details = {"threshold_source": source, "alpha": num(result.get("alpha")),
               "critical_value": crit, "n_tested": n_tested}
    if thr is None:
        return not_applicable("max_standardised_residual", "neither a tolerance nor the "
                              "engine's critical value is known", value=mx, details=details)
    return compare("max_standardised_residual", mx, thr, what="max |w|", details=details,
                   plots=plots, missing_reason="the result has no standardised residuals "
                   "(no redundancy, or not computed)")


def rejections_check(result: Mapping[str, Any], tol: Mapping[str, Any], n_obs: Any,
                count: int | None = None, unit_label: str = "observations") -> dict[str, Any]:
    rej = result.get("rejected")
    n = num(n_obs)
    if rej is None and count is None:
        return not_applicable("outlier_rejections", "the result does not report data-snooping "
                              "rejections")
    k = count if count is not None else len(rej or [])
    if not n:
        return not_applicable("outlier_rejections", f"the number of {unit_label} is unknown, "
                              "the rejected share cannot be judged", value=k)
    allowed = math.floor(tol["max_rejected_fraction"] * n)
    details = {f"n_{unit_label}": int(n), "fraction": k / n,
               "max_fraction": tol["max_rejected_fraction"]}
    if isinstance(rej, list) and rej and isinstance(rej[0], dict):
        details["first"] = "; ".join(describe_rejection(r, result.get("station_ids") or [])
                                     for r in rej[:5])
    return compare("outlier_rejections", k, allowed, what=f"{k} rejected {unit_label}",
                   details=details, plots=["residuals"])


def describe_rejection(r: Mapping[str, Any], station_ids: Sequence[str] = ()) -> str:
    """One line naming a rejected observation (multilateration or wMPS layouts)."""
    w = fmt(num(r.get("w")))
    if "transmitter" in r:
        return f"receiver {r.get('receiver')} / {r.get('transmitter')} plane {r.get('plane')} " \
               f"(w = {w})"
    if r.get("kind") == "control":
        return f"control point {r.get('control_index')} {r.get('axis')} (w = {w})"
    if r.get("kind") == "scale_bar":
        return f"scale bar {r.get('bar')} (w = {w})"
    s = r.get("station")
    sid = station_ids[s] if isinstance(s, int) and 0 <= s < len(station_ids) else s
    if s is None:
        return f"target {r.get('target')} (whole target, w = {w})"
    return f"target {r.get('target')} / station {sid} (w = {w})"


def rejected_table(result: Mapping[str, Any]) -> dict[str, Any]:
    ids = result.get("station_ids") or []
    rows = [{"observation": describe_rejection(r, ids), "w": num(r.get("w")),
             "residual": num(r.get("residual"))}
            for r in result.get("rejected") or [] if isinstance(r, dict)]
    return {"id": "rejected", "title": "Observations rejected by data snooping (in order)",
            "columns": [{"key": "observation", "label": "Observation"},
                        {"key": "w", "label": "w when rejected"},
                        {"key": "residual", "label": "Residual (mm or rad)"}],
            "rows": rows[:100], "total_rows": len(rows),
            "note": "Rows and columns are 0-based positions in the session's tables."}


def parameter_sigma_check(names: Sequence[str], sig: np.ndarray | None, limit: float, *,
                           selector, label: str, extra: Mapping[str, Any] | None = None,
                           plots: Sequence[str] = ("sigmas",), source: str = "",
                           coverage: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Largest selected parameter sigma against ``limit``.  With ``coverage`` (a result's
    coverage statement) the details also give that parameter's 95 % expanded uncertainty
    k_1d sigma (k_1d = t(0.975; dof)) and the coverage convention."""
    if sig is None or not len(names) or len(names) != sig.size:
        return not_applicable("parameter_sigmas", "no parameter covariance in the result",
                              unit="mm", comparison="<=", threshold=limit)
    idx = [k for k, n in enumerate(names) if selector(n)]
    if not idx:
        return not_applicable("parameter_sigmas", f"no {label} among the parameters",
                              unit="mm", comparison="<=", threshold=limit)
    vals = sig[idx]
    if not np.isfinite(vals).any():
        return not_applicable("parameter_sigmas", "parameter sigmas are not finite", unit="mm",
                              comparison="<=", threshold=limit)
    k = idx[int(np.nanargmax(vals))]
    details = {"worst_parameter": names[k], "n_parameters": len(idx),
               "n_over": int(np.sum(vals > limit)), "checked": label, **(extra or {})}
    if source:
        details["source"] = source
    if coverage and num(coverage.get("k_1d")) is not None:
        details["expanded_95"] = float(np.nanmax(vals)) * float(coverage["k_1d"])
        details.update(coverage_details({"coverage": coverage}))
    return compare("parameter_sigmas", float(np.nanmax(vals)), limit, unit="mm",
                   what=f"largest {label} sigma ({names[k]})", details=details, plots=plots)


def mc_check(result: Mapping[str, Any], tol: Mapping[str, Any], names: Sequence[str]
              ) -> dict[str, Any]:
    mc = result.get("monte_carlo")
    band = tol["mc_ratio_band"]
    if not mc:
        return not_applicable("monte_carlo", "no Monte Carlo run (monte_carlo_trials = 0 in "
                              "the session options)", comparison="<=", threshold=band)
    ratio = arr(mc.get("ratio"), 1)
    if ratio is None:
        s_mc, s_lin = arr(mc.get("sigmas"), 1), arr(mc.get("linear_sigmas"), 1)
        if s_mc is not None and s_lin is not None and s_mc.shape == s_lin.shape:
            with np.errstate(invalid="ignore", divide="ignore"):
                ratio = s_mc / s_lin
    if ratio is None or not np.isfinite(ratio).any():
        return not_applicable("monte_carlo", "the Monte Carlo result carries no sigma ratios",
                              comparison="<=", threshold=band)
    dev = np.abs(ratio - 1)
    k = int(np.nanargmax(dev))
    details = {"trials": mc.get("trials"), "worst_parameter": names[k] if k < len(names)
               else k, "min_ratio": float(np.nanmin(ratio)), "max_ratio": float(np.nanmax(ratio))}
    return compare("monte_carlo", float(dev[k]), band, what="max |σ_MC/σ_lin − 1|",
                   details=details, plots=["sigmas"])


#: how E_n is formed (docs/DESIGN.md, "Coverage convention")
EN_CONVENTION = (
    "E_n = sqrt(e^T C^-1 e) / k, e = measured - known, C the covariance of the difference "
    "(s0^2-scaled measurement covariance + reference uncertainty), k^2 = 3 F(0.95; 3, dof) "
    "with the Welch-Satterthwaite dof of C (chi-square 2.796 when the dof is infinite): a "
    "correct covariance gives E_n <= 1 at 95 % of points. U = k times the standard "
    "uncertainty along the error; dof empty = infinite (a-priori covariance).")


def coverage_details(result: Mapping[str, Any]) -> dict[str, Any]:
    """The coverage statement of an engine result (``coverage``: probability, dof, method,
    k_1d / k_3d) for a check's details or a report's notes; {} if the result has none."""
    cov = result.get("coverage")
    if not isinstance(cov, Mapping):
        return {}
    keys = ("probability", "dof", "calibration_dof", "method", "k_1d", "k_2d", "k_3d")
    return {f"coverage_{k}": cov[k] for k in keys if k in cov}


def reference_check(refs: Sequence[Mapping[str, Any]] | None, tol: Mapping[str, Any],
                    why_none: str) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """E_n = |error| / U at reference points -> (check, table)."""
    if not refs:
        return not_applicable("reference_points", why_none, comparison="<=",
                              threshold=tol["max_en"]), None
    rows = []
    for k, r in enumerate(refs):
        e = arr(r.get("error"))
        en = num(r.get("en"))
        rows.append({"id": r.get("id") or f"#{r.get('index', k)}", "index": r.get("index"),
                     "dx": num(e[0]) if e is not None and e.size == 3 else None,
                     "dy": num(e[1]) if e is not None and e.size == 3 else None,
                     "dz": num(e[2]) if e is not None and e.size == 3 else None,
                     "error_norm": num(r.get("error_norm")),
                     "expanded_uncertainty": num(r.get("expanded_uncertainty")),
                     "coverage_factor": num(r.get("coverage_factor")),
                     "dof": num(r.get("dof")),
                     "en": en, "pass": None if en is None else en <= tol["max_en"]})
    ens = [r["en"] for r in rows if r["en"] is not None]
    worst = max(rows, key=lambda r: -1 if r["en"] is None else r["en"])
    errs = [r["error_norm"] for r in rows if r["error_norm"] is not None]
    details = {"n_reference_points": len(rows), "worst_point": worst["id"],
               "max_error": max(errs) if errs else None,
               "n_failed": sum(1 for r in rows if r["pass"] is False),
               "n_without_en": sum(1 for r in rows if r["en"] is None),
               "coverage": EN_CONVENTION}
    table = {"id": "reference_points", "title": "Reference points: error = measured − known",
             "columns": [{"key": "id", "label": "Point"},
                         {"key": "dx", "label": "Δx", "unit": "mm"},
                         {"key": "dy", "label": "Δy", "unit": "mm"},
                         {"key": "dz", "label": "Δz", "unit": "mm"},
                         {"key": "error_norm", "label": "|e|", "unit": "mm"},
                         {"key": "expanded_uncertainty", "label": "U (95 %)", "unit": "mm"},
                         {"key": "coverage_factor", "label": "k (3-D, 95 %)"},
                         {"key": "dof", "label": "dof"},
                         {"key": "en", "label": "E_n"}, {"key": "pass", "label": "Pass"}],
             "rows": rows, "total_rows": len(rows),
             "note": EN_CONVENTION}
    c = compare("reference_points", max(ens) if ens else None, tol["max_en"], what="max E_n",
                details=details, plots=["reference"], missing_reason="no reference point has "
                "an expanded uncertainty, E_n cannot be formed")
    return c, table

