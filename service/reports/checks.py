"""Pure QA logic: engine result + tolerances -> the JSON report (no I/O, no plotting).

Every function here takes plain dicts (the engines' ``to_dict()`` output as the runners store
it) and returns JSON-able dicts that validate against :class:`schemas.reports.Report`.
Lengths are mm, angles rad, PDOP / geometry figures dimensionless.

A check that cannot be evaluated (the result lacks the data, or the check does not apply to
the job kind) is reported with status ``not_applicable`` and the reason; it is never dropped.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats

from schemas.networks import Tolerances

#: Largest share of observations data snooping may reject before the check fails. Not (yet)
#: a field of :class:`schemas.networks.Tolerances`; read from the tolerances dict if present.
#: Rows of point tables (worst points) shown in a report; the result holds all of them.
MAX_TABLE_ROWS = 20

CHECK_ORDER = ("convergence", "global_test", "max_standardised_residual", "outlier_rejections",
               "parameter_sigmas", "geometry", "monte_carlo", "reference_points")

TITLES = {
    "calibration_version": "Calibration version used",
    "points_solved": "Points solved",
    "convergence": "Convergence",
    "global_test": "Global test of the variance factor",
    "max_standardised_residual": "Largest standardised residual |w|",
    "outlier_rejections": "Data-snooping rejections",
    "outlier_flags": "Points flagged as outliers",
    "parameter_sigmas": "Parameter standard deviations",
    "geometry": "Geometry (PDOP) over the measured points",
    "monte_carlo": "Linearised vs Monte Carlo uncertainty",
    "reference_points": "Errors at reference points (E_n)",
    "drift": "Drift since the previous version",
}


# --------------------------------------------------------------------------- small helpers
def arr(x: Any, dims: int | None = None) -> np.ndarray | None:
    """Nested lists (None = missing) -> float array with NaN; None stays None."""
    if x is None:
        return None
    try:
        a = np.array(x, dtype=float)
    except (TypeError, ValueError):
        return None
    if dims is not None and a.ndim != dims:
        return None
    return a


def num(x: Any) -> float | None:
    """A finite float, or None."""
    if x is None or isinstance(x, bool):
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def jsonable(x: Any) -> Any:
    """numpy scalars / arrays -> Python; NaN / inf -> None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.bool_ | bool):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return num(x)
    return x


def resolve_tolerances(raw: Mapping[str, Any] | None) -> tuple[dict[str, Any], list[str]]:
    """The network's tolerances with defaults filled in, plus notes on anything ignored."""
    notes: list[str] = []
    raw = dict(raw or {})
    known = {k: v for k, v in raw.items() if k in Tolerances.model_fields}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        notes.append(f"unknown tolerance keys ignored: {', '.join(unknown)}")
    try:
        tol = Tolerances.model_validate(known).model_dump()
    except ValueError as exc:
        notes.append(f"network tolerances invalid ({exc.__class__.__name__}); defaults used")
        tol = Tolerances().model_dump()
    return tol, notes


def check(cid: str, status: str, *, value: Any = None, unit: str | None = None,
          comparison: str = "none", threshold: float | None = None, lower: float | None = None,
          upper: float | None = None, reason: str | None = None,
          details: Mapping[str, Any] | None = None, plots: Sequence[str] = (),
          title: str | None = None) -> dict[str, Any]:
    """One check dict (see :class:`schemas.reports.Check`)."""
    return {"id": cid, "title": title or TITLES.get(cid, cid), "status": status,
            "value": jsonable(value), "unit": unit, "comparison": comparison,
            "threshold": num(threshold), "lower": num(lower), "upper": num(upper),
            "reason": reason, "details": jsonable(dict(details or {})), "plots": list(plots)}


def not_applicable(cid: str, reason: str, **kw: Any) -> dict[str, Any]:
    return check(cid, "not_applicable", reason=reason, **kw)


def compare(cid: str, value: float | None, threshold: float | None, *, op: str = "<=",
            unit: str | None = None, what: str = "", fail_status: str = "fail",
            **kw: Any) -> dict[str, Any]:
    """``value op threshold`` -> pass / fail (or ``fail_status``); n/a if value is missing."""
    if value is None or threshold is None:
        return not_applicable(cid, kw.pop("missing_reason", None) or
                              f"{what or 'the figure'} could not be computed",
                              unit=unit, comparison=op, threshold=threshold, **kw)
    ok = value <= threshold if op == "<=" else value >= threshold
    status = "pass" if ok else fail_status
    reason = kw.pop("reason", None)
    if reason is None and not ok:
        reason = f"{what or 'value'} {fmt(value)} {'exceeds' if op == '<=' else 'is below'} " \
                 f"the threshold {fmt(threshold)}{' ' + unit if unit else ''}"
    kw.pop("missing_reason", None)
    return check(cid, status, value=value, unit=unit, comparison=op, threshold=threshold,
                 reason=reason, **kw)


def fmt(v: Any, unit: str | None = None, digits: int = 4) -> str:
    """The display form of a figure (shared with the HTML template).

    Lengths in mm of 1 mm or more keep 4 decimals (0.1 µm), so coordinates are not rounded
    away; everything else shows ``digits`` significant digits.
    """
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        if v == 0:
            return "0"
        if unit == "mm" and 1 <= abs(v) < 1e7:
            return f"{v:.4f}"
        if 1e-3 <= abs(v) < 1e6:
            return f"{v:.{digits}g}"
        return f"{v:.{digits - 1}e}"
    return str(v)


def sigmas_from(result: Mapping[str, Any]) -> np.ndarray | None:
    s = arr(result.get("parameter_sigmas"), 1)
    if s is None:
        cov = arr(result.get("covariance"), 2)
        if cov is not None and cov.shape[0] == cov.shape[1]:
            s = np.sqrt(np.clip(np.diag(cov), 0, None))
    return s


def correlation(cov: np.ndarray) -> np.ndarray:
    d = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = cov / d[:, None] / d[None, :]
    return np.clip(c, -1, 1)


# --------------------------------------------------------------------------- shared checks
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
                     "en": en, "pass": None if en is None else en <= tol["max_en"]})
    ens = [r["en"] for r in rows if r["en"] is not None]
    worst = max(rows, key=lambda r: -1 if r["en"] is None else r["en"])
    errs = [r["error_norm"] for r in rows if r["error_norm"] is not None]
    details = {"n_reference_points": len(rows), "worst_point": worst["id"],
               "max_error": max(errs) if errs else None,
               "n_failed": sum(1 for r in rows if r["pass"] is False),
               "n_without_en": sum(1 for r in rows if r["en"] is None)}
    table = {"id": "reference_points", "title": "Reference points: error = measured − known",
             "columns": [{"key": "id", "label": "Point"},
                         {"key": "dx", "label": "Δx", "unit": "mm"},
                         {"key": "dy", "label": "Δy", "unit": "mm"},
                         {"key": "dz", "label": "Δz", "unit": "mm"},
                         {"key": "error_norm", "label": "|e|", "unit": "mm"},
                         {"key": "expanded_uncertainty", "label": "U (k=2)", "unit": "mm"},
                         {"key": "en", "label": "E_n"}, {"key": "pass", "label": "Pass"}],
             "rows": rows, "total_rows": len(rows),
             "note": "E_n = |e| / U, U the expanded (k = 2) uncertainty of the difference."}
    c = compare("reference_points", max(ens) if ens else None, tol["max_en"], what="max E_n",
                details=details, plots=["reference"], missing_reason="no reference point has "
                "an expanded uncertainty, E_n cannot be formed")
    return c, table


def _parameter_sigma_check(names: Sequence[str], sig: np.ndarray | None, limit: float, *,
                           selector, label: str, extra: Mapping[str, Any] | None = None,
                           plots: Sequence[str] = ("sigmas",), source: str = ""
                           ) -> dict[str, Any]:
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
    return compare("parameter_sigmas", float(np.nanmax(vals)), limit, unit="mm",
                   what=f"largest {label} sigma ({names[k]})", details=details, plots=plots)


def _geometry_check(values: np.ndarray | None, limit: float, *, what: str, missing: str,
                    title: str | None = None, plots: Sequence[str] = ("geometry",),
                    extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    if values is None or values.size == 0:
        return not_applicable("geometry", missing, comparison="<=", threshold=limit,
                              title=title)
    v = values[~np.isnan(values)]
    n_inf = int(np.sum(np.isinf(v)))
    fin = v[np.isfinite(v)]
    details = {"n_points": int(values.size), "n_singular": n_inf,
               "median": float(np.median(fin)) if fin.size else None,
               "min": float(fin.min()) if fin.size else None,
               "n_over": int(np.sum(v > limit)), **(extra or {})}
    if not v.size:
        return not_applicable("geometry", f"no {what} could be evaluated", comparison="<=",
                              threshold=limit, details=details, title=title)
    mx = float(v.max())
    return compare("geometry", mx if math.isfinite(mx) else None, limit, what=f"largest {what}",
                   details=details, plots=plots, title=title,
                   missing_reason=f"{n_inf} point(s) have singular geometry (infinite {what})")


def _points_solved(status: Sequence[Any] | None, ok: Sequence[Any] | None) -> dict[str, Any]:
    if ok is None and status is None:
        return not_applicable("points_solved", "the result has no per-point status")
    if ok is None:
        ok = [s == "ok" for s in status]  # type: ignore[union-attr]
    okv = np.asarray(ok, bool)
    n, n_ok = int(okv.size), int(okv.sum())
    counts: dict[str, Any] = {"n_points": n, "n_ok": n_ok}
    if status is not None:
        vals, cnt = np.unique(np.asarray(status, dtype=str), return_counts=True)
        counts.update({f"status: {v}": int(c) for v, c in zip(vals, cnt, strict=True)})
    frac = n_ok / n if n else 0.0
    if n_ok == n:
        st, reason = "pass", None
    elif n_ok == 0:
        st, reason = "fail", "no point could be solved"
    else:
        st, reason = "warn", f"{n - n_ok} of {n} points have no position (see status counts)"
    return check("points_solved", st, value=frac, comparison=">=", threshold=1.0,
                 reason=reason, details=counts, unit="fraction")


def _calibration_used(cal: Mapping[str, Any] | None) -> dict[str, Any]:
    if not cal:
        return not_applicable("calibration_version", "the job names no calibration version")
    st = cal.get("status")
    details = {"number": cal.get("number"), "id": cal.get("id"), "status": st}
    if st in ("active", "approved", "superseded"):
        return check("calibration_version", "pass", value=st, details=details)
    if st == "rejected":
        return check("calibration_version", "fail", value=st, details=details,
                     reason="measured with a calibration version that review rejected")
    if st is None:
        return not_applicable("calibration_version", "the status of the version used is not "
                              "known to the report", details=details)
    return check("calibration_version", "warn", value=st, details=details,
                 reason=f"measured with a {st} version (not approved)")


def _verdict(checks: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    counts = {s: 0 for s in ("pass", "fail", "warn", "not_applicable")}
    for c in checks:
        counts[c["status"]] += 1
    failed = [c["id"] for c in checks if c["status"] == "fail"]
    warned = [c["id"] for c in checks if c["status"] == "warn"]
    na = [c["id"] for c in checks if c["status"] == "not_applicable"]
    status = "fail" if failed else "pass"
    text = (f"FAIL: {len(failed)} check(s) failed ({', '.join(failed)})" if failed else
            f"PASS: all {counts['pass']} evaluated checks passed")
    if warned:
        text += f"; {len(warned)} warning(s)"
    if na:
        text += f"; {len(na)} not applicable"
    return {"status": status, "text": text, "counts": counts, "failed": failed,
            "warnings": warned, "not_applicable": na}


def station_index(name: str) -> tuple[int, int] | None:
    """'y3' -> (station 3, coordinate 1); 'x0' (home) -> (0, 0); other names -> None."""
    if len(name) >= 2 and name[0] in "xyz" and name[1:].isdigit():
        return int(name[1:]), "xyz".index(name[0])
    return None


# --------------------------------------------------------------------------- per kind
def _selfcal(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
             ) -> tuple[list, list, dict, list]:
    checks: list[dict] = []
    tables: list[dict] = []
    notes: list[str] = []
    checks.append(convergence_check(result))
    gt = result.get("global_test") or {}
    checks.append(global_test_check(result.get("variance_factor", gt.get("variance_factor")),
                                    result.get("dof", gt.get("dof")), tol["global_test_alpha"],
                                    gt, plots=["histogram"]))
    checks.append(_w_check(result, tol))
    checks.append(_rejections(result, tol, n_obs=result.get("n_observations")))
    if result.get("rejected"):
        tables.append(_rejected_table(result))
    names = list(result.get("parameter_names") or [])
    sig = sigmas_from(result)
    home = [k for k, n in enumerate(names) if (station_index(n) or (1, 0))[0] == 0]
    extra = {"max_home_sigma": float(np.nanmax(sig[home])) if sig is not None and home
             and sig.size == len(names) else None}
    checks.append(_parameter_sigma_check(
        names, sig, tol["max_parameter_sigma"], label="station coordinate",
        selector=lambda n: (station_index(n) or (0, 0))[0] > 0, extra=extra))
    checks.append(_geometry_check(_pdop_of(result, "targets"), tol["max_pdop"],
                                  what="PDOP", missing="no PDOP and no target coordinates "
                                  "in the result", extra={"points": "targets"}))
    checks.append(_mc_check(result, tol, names))
    refs = result.get("reference_checks")
    c, t = reference_check(refs, tol, "a self-calibration session carries no reference points")
    checks.append(c)
    if t:
        tables.append(t)
    tables.insert(0, _stations_table(result, sig, names))
    tables.insert(1, _parameter_table(names, arr(result.get("parameters"), 1), sig,
                                      result.get("monte_carlo")))
    dt = result.get("datum") or {}
    summary = {"n_stations": len(result.get("stations") or []),
               "n_targets": len(result.get("targets") or []),
               "n_observations": result.get("n_observations"),
               "n_parameters": len(names), "variance_factor": num(result.get("variance_factor")),
               "dof": result.get("dof"), "iterations": result.get("iterations"),
               "datum": dt.get("description") or dt.get("type"),
               "max_standardised_residual": num(result.get("max_standardised_residual")),
               "n_rejected": len(result.get("rejected") or [])}
    return checks, tables, summary, notes


def _w_check(result: Mapping[str, Any], tol: Mapping[str, Any], *,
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


def _rejections(result: Mapping[str, Any], tol: Mapping[str, Any], n_obs: Any,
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


def _rejected_table(result: Mapping[str, Any]) -> dict[str, Any]:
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


def _mc_check(result: Mapping[str, Any], tol: Mapping[str, Any], names: Sequence[str]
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


def _pdop_of(result: Mapping[str, Any], points_key: str) -> np.ndarray | None:
    p = arr(result.get("pdop"), 1)
    if p is not None:
        return p
    st, pts = arr(result.get("stations"), 2), arr(result.get(points_key), 2)
    if st is None or pts is None:
        return None
    return pdop_values(pts, st)


def pdop_values(points: np.ndarray, stations: np.ndarray) -> np.ndarray:
    """PDOP = sqrt(trace((AᵀA)⁻¹)), rows of A the unit vectors from each point to the
    stations (dimensionless; inf where singular, NaN for non-finite points). Vectorised."""
    P = np.asarray(points, float)
    d = np.asarray(stations, float)[None, :, :] - P.reshape(-1, 1, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = d / np.linalg.norm(d, axis=-1, keepdims=True)
    M = np.einsum("kni,knj->kij", e, e)
    fin = np.isfinite(M).all(axis=(1, 2))
    M = np.where(fin[:, None, None], M, np.eye(3))
    det = np.linalg.det(M)
    good = fin & (det > 1e-12)
    inv = np.linalg.inv(np.where(good[:, None, None], M, np.eye(3)))
    val = np.where(good, np.sqrt(np.abs(np.trace(inv, axis1=1, axis2=2))), np.inf)
    val = np.where(fin, val, np.nan)
    return val.reshape(P.shape[:-1])


def _stations_table(result: Mapping[str, Any], sig: np.ndarray | None, names: Sequence[str]
                    ) -> dict[str, Any]:
    st = arr(result.get("stations"), 2)
    ids = list(result.get("station_ids") or [])
    dp = arr(result.get("dead_paths"), 1)
    home = arr(result.get("home"), 1)
    sg: dict[tuple[int, int], float | None] = {}
    if sig is not None and sig.size == len(names):
        for k, n in enumerate(names):
            si = station_index(n)
            if si:
                sg[si] = num(sig[k])
    rows = []
    n = 0 if st is None else st.shape[0]
    for i in range(n):
        row: dict[str, Any] = {"station": ids[i] if i < len(ids) else f"B{i + 1}"}
        for c, ax in enumerate("xyz"):
            row[ax] = num(st[i, c])
            row["s" + ax] = sg.get((i + 1, c))
        row["dead_path"] = num(dp[i]) if dp is not None and i < dp.size else None
        rows.append(row)
    if home is not None and home.size == 3:
        row = {"station": "home P0", **{ax: num(home[c]) for c, ax in enumerate("xyz")},
               **{"s" + ax: sg.get((0, c)) for c, ax in enumerate("xyz")}, "dead_path": None}
        rows.append(row)
    return {"id": "stations", "title": "Stations and home point (datum frame)",
            "columns": [{"key": "station", "label": "Station"},
                        *({"key": ax, "label": ax, "unit": "mm"} for ax in "xyz"),
                        *({"key": "s" + ax, "label": "σ" + ax, "unit": "mm"} for ax in "xyz"),
                        {"key": "dead_path", "label": "Dead path", "unit": "mm"}],
            "rows": rows, "total_rows": len(rows),
            "note": "σ '–' = fixed by the datum (not estimated)."}


def _parameter_table(names: Sequence[str], values: np.ndarray | None, sig: np.ndarray | None,
                     mc: Mapping[str, Any] | None, title: str = "System parameters",
                     unit_of=lambda n: "mm") -> dict[str, Any]:
    s_mc = arr((mc or {}).get("sigmas"), 1)
    ratio = arr((mc or {}).get("ratio"), 1)
    rows = []
    for k, n in enumerate(names):
        rows.append({"parameter": n,
                     "value": num(values[k]) if values is not None and k < values.size else None,
                     "sigma": num(sig[k]) if sig is not None and k < sig.size else None,
                     "unit": unit_of(n),
                     "sigma_mc": num(s_mc[k]) if s_mc is not None and k < s_mc.size else None,
                     "ratio": num(ratio[k]) if ratio is not None and k < ratio.size else None})
    cols = [{"key": "parameter", "label": "Parameter"}, {"key": "value", "label": "Value"},
            {"key": "sigma", "label": "σ (linearised)"}, {"key": "unit", "label": "Unit"}]
    if mc:
        cols += [{"key": "sigma_mc", "label": "σ (Monte Carlo)"},
                 {"key": "ratio", "label": "σ_MC / σ_lin"}]
    return {"id": "parameters", "title": title, "columns": cols, "rows": rows,
            "total_rows": len(rows), "note": None}


def _worst_points(result: Mapping[str, Any], geom: np.ndarray | None, ok: np.ndarray,
                  label: str) -> dict[str, Any] | None:
    pts = arr(result.get("points", result.get("positions")), 2)
    cov = arr(result.get("covariance"), 3)
    if pts is None:
        return None
    k = pts.shape[0]
    ids = result.get("point_ids") or result.get("receiver_ids") or [None] * k
    order = np.arange(k)
    if geom is not None and geom.size == k:
        g = np.where(ok & np.isfinite(geom), geom, -np.inf)
        order = np.argsort(-g, kind="stable")
    sel = [int(i) for i in order if ok[i]][:MAX_TABLE_ROWS]
    rows = []
    for i in sel:
        s3 = (math.sqrt(max(float(np.trace(cov[i])), 0.0))
              if cov is not None and cov.shape[0] == k and np.isfinite(cov[i]).all() else None)
        rows.append({"point": ids[i] if ids[i] is not None else f"#{i}", "index": i,
                     "x": num(pts[i, 0]), "y": num(pts[i, 1]), "z": num(pts[i, 2]),
                     "u3d": s3, "geometry": num(geom[i]) if geom is not None and geom.size == k
                     else None})
    return {"id": "worst_points", "title": f"Points with the largest {label}",
            "columns": [{"key": "point", "label": "Point"}, {"key": "index", "label": "Row"},
                        *({"key": ax, "label": ax, "unit": "mm"} for ax in "xyz"),
                        {"key": "u3d", "label": "u_3D = √tr C", "unit": "mm"},
                        {"key": "geometry", "label": label}],
            "rows": rows, "total_rows": int(ok.sum()),
            "note": f"{len(rows)} of {int(ok.sum())} solved points, largest {label} first; "
                    "all points are in the job result."}


def _calibration_sigma_check(cal: Mapping[str, Any] | None, tol: Mapping[str, Any],
                             wmps: bool) -> dict[str, Any]:
    """Parameter sigmas of the calibration version a measurement used."""
    limit = tol["max_parameter_sigma"]
    if not cal or cal.get("covariance") is None:
        return not_applicable("parameter_sigmas", "a measurement estimates no system "
                              "parameters and the covariance of the version used is not "
                              "available to the report", unit="mm", comparison="<=",
                              threshold=limit)
    cov = arr(cal["covariance"], 2)
    names = list(cal.get("parameter_names") or [])
    sig = None if cov is None else np.sqrt(np.clip(np.diag(cov), 0, None))
    sel = ((lambda n: n.split(".")[-1].startswith("T_")) if wmps
           else (lambda n: (station_index(n) or (0, 0))[0] > 0))
    return _parameter_sigma_check(
        names, sig, limit, selector=sel, plots=(),
        label="transmitter translation" if wmps else "station coordinate",
        source=f"calibration version {cal.get('number')}")


def _measure(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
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
    checks = [_calibration_used({**(result.get("calibration_version") or {}),
                                 **({"status": cal.get("status")} if cal else {})}),
              _points_solved(status, ok)]
    checks.append(_status_convergence(status))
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
        checks.append(_w_check(result, tol, plots=("histogram",), mask=ok))
    else:
        checks.append(not_applicable("max_standardised_residual", "the trilateration result "
                                     "carries no standardised residuals"))
    if result.get("rejected") is not None:
        checks.append(_rejections(result, tol, n_obs=result.get("n_observations")))
    else:
        checks.append(not_applicable("outlier_rejections", "trilateration does not reject "
                                     "observations"))
    checks.append(_calibration_sigma_check(cal, tol, wmps=False))
    geom = _pdop_of_points(result, ctx)
    checks.append(_geometry_check(None if geom is None else geom[ok], tol["max_pdop"],
                                  what="PDOP", missing="no PDOP in the result",
                                  extra={"points": "solved points"}))
    checks.append(not_applicable("monte_carlo", "Monte Carlo is not run for measurements; "
                                 "point covariances are propagated linearly"))
    c, t = reference_check(result.get("reference_checks"), tol,
                           "the session carries no reference points")
    checks.append(c)
    if t:
        tables.append(t)
    wp = _worst_points(result, geom, ok, "PDOP")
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
    summary.update(_u3d_summary(arr(result.get("covariance"), 3), ok))
    return checks, tables, summary, notes


def _u3d_summary(cov: np.ndarray | None, ok: np.ndarray) -> dict[str, Any]:
    if cov is None or cov.shape[0] != ok.size or not ok.any():
        return {}
    u = np.sqrt(np.clip(np.trace(cov[ok], axis1=1, axis2=2), 0, None))
    return {"median_u3d": num(np.nanmedian(u)), "max_u3d": num(np.nanmax(u))}


def _pdop_of_points(result: Mapping[str, Any], ctx: Mapping[str, Any]) -> np.ndarray | None:
    p = arr(result.get("pdop"), 1)
    if p is not None:
        return p
    st = arr(ctx.get("stations"), 2)
    pts = arr(result.get("points"), 2)
    if st is None or pts is None:
        return None
    return pdop_values(pts, st)


def status_labels(result: Mapping[str, Any]) -> list[str] | None:
    """Per-point status as text: codes mapped through ``messages`` when the engine gives
    integer codes (multilateration), strings kept (wMPS)."""
    status = result.get("status")
    if not isinstance(status, list):
        return None
    msgs = result.get("messages") or {}
    return [str(msgs.get(str(x), x)) if not isinstance(x, str) else x for x in status]


def _status_convergence(status: Sequence[Any] | None) -> dict[str, Any]:
    if status is None:
        return not_applicable("convergence", "the result has no per-point status")
    st = np.char.replace(np.asarray(status, dtype=str), " ", "_")
    bad = int(np.sum(np.char.startswith(st, "no_convergence")))
    return check("convergence", "pass" if bad == 0 else "warn", value=bad == 0,
                 comparison="is_true", details={"n_not_converged": bad, "n_points": int(st.size)},
                 reason=None if bad == 0 else f"{bad} point(s) did not converge (no position "
                 "reported for them)")


def _plan(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
          ) -> tuple[list, list, dict, list]:
    why = "a layout plan predicts from nominal geometry; no observations are adjusted"
    notes: list[str] = []
    checks = [not_applicable("convergence", why), not_applicable("global_test", why),
              not_applicable("max_standardised_residual", why),
              not_applicable("outlier_rejections", why)]
    names = list(result.get("parameter_names") or [])
    sig = sigmas_from(result)
    checks.append(_parameter_sigma_check(
        names, sig, tol["max_parameter_sigma"], label="predicted station coordinate",
        selector=lambda n: (station_index(n) or (0, 0))[0] > 0))
    zone = result.get("zone") or _zone_from_grid(result.get("pdop_map"),
                                                  num(ctx.get("pdop_threshold")))
    zdet = {"zone_threshold": num(zone.get("threshold")),
            "zone_fraction": num(zone.get("fraction")),
            "sum_of_variances": num(result.get("sum_of_variances"))}
    checks.append(_geometry_check(_pdop_of(result, "targets"), tol["max_pdop"], what="PDOP",
                                  title="Geometry (PDOP) over the planned targets",
                                  missing="no PDOP and no targets in the plan",
                                  plots=("geometry", "pdop_map"), extra=zdet))
    checks.append(_mc_check(result, tol, names) if result.get("monte_carlo") else
                  not_applicable("monte_carlo", "planning propagates the covariance linearly; "
                                 "no Monte Carlo was requested", comparison="<=",
                                 threshold=tol["mc_ratio_band"]))
    checks.append(not_applicable("reference_points", "a layout plan has no measured points"))
    values = arr(result.get("parameters"), 1)
    if values is None:
        values = _values_for(names, result, False)
    tables = [_parameter_table(names, values, sig, None,
                               title="Predicted parameter uncertainty (at the nominal layout, "
                                     "datum frame)")]
    tables.append(_stations_table({**result, "dead_paths": None}, sig, names))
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
    return checks, tables, summary, notes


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


def _transmitter_rows(trs: Sequence[Mapping[str, Any]], ids: Sequence[str],
                      cov: np.ndarray | None) -> list[dict[str, Any]]:
    rows = []
    for i, tr in enumerate(trs):
        R, T = arr(tr.get("R"), 2), arr(tr.get("T"), 1)
        c = -R.T @ T if R is not None and T is not None else np.full(3, np.nan)
        row: dict[str, Any] = {"transmitter": ids[i] if i < len(ids) else f"T{i + 1}",
                               "cx": num(c[0]), "cy": num(c[1]), "cz": num(c[2])}
        if cov is not None and cov.shape[0] >= 6 * (i + 1):
            s = np.sqrt(np.clip(np.diag(cov)[6 * i:6 * i + 6], 0, None))
            cc = transmitter_centre_cov(R, T, cov[6 * i:6 * i + 6, 6 * i:6 * i + 6])
            sc = np.sqrt(np.clip(np.diag(cc), 0, None)) if cc is not None else [None] * 3
            row.update({"s_rot": num(1e6 * float(np.max(s[:3]))),
                        "s_T": num(float(np.max(s[3:]))),
                        "scx": num(sc[0]), "scy": num(sc[1]), "scz": num(sc[2])})
        rows.append(row)
    return rows


def transmitter_centre_cov(R: np.ndarray | None, T: np.ndarray | None, C6: np.ndarray
                           ) -> np.ndarray | None:
    """Covariance (3, 3) mm² of the centre c = -Rᵀ T from the pose covariance (rad, mm).

    With R = Exp([δ]×) R̂ and T = T̂ + dT: dc = -R̂ᵀ [T]× ... precisely dc = R̂ᵀ [T]× δ - R̂ᵀ dT.
    """
    if R is None or T is None:
        return None
    Tx = np.array([[0, -T[2], T[1]], [T[2], 0, -T[0]], [-T[1], T[0], 0]])
    J = np.hstack([R.T @ Tx, -R.T])
    return J @ C6 @ J.T


def _wmps_orientation(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
                      ) -> tuple[list, list, dict, list]:
    tables: list[dict] = []
    checks = [convergence_check(result)]
    gt = result.get("global_test") or {}
    checks.append(global_test_check(result.get("variance_factor", gt.get("variance_factor")),
                                    result.get("dof", gt.get("dof")), tol["global_test_alpha"],
                                    gt, plots=["histogram"]))
    checks.append(_w_check(result, tol))
    checks.append(_rejections(result, tol, n_obs=result.get("n_observations")))
    if result.get("rejected"):
        tables.append(_rejected_table(result))
    cal = result.get("calibration") or result
    names = list(cal.get("parameter_names") or result.get("parameter_names") or [])
    cov = arr(cal.get("covariance", result.get("covariance")), 2)
    sig = sigmas_from({"covariance": cov, "parameter_sigmas": result.get("parameter_sigmas")})
    rot = [k for k, n in enumerate(names) if ".rot_" in n]
    extra = {"max_rotation_sigma_urad": float(1e6 * np.nanmax(sig[rot])) if sig is not None
             and rot and sig.size == len(names) else None}
    checks.append(_parameter_sigma_check(names, sig, tol["max_parameter_sigma"],
                                         label="transmitter translation",
                                         selector=lambda n: ".T_" in n, extra=extra))
    g = arr(result.get("geometry"), 1)
    checks.append(_geometry_check(g, tol["max_pdop"], what="geometry figure",
                                  title="Geometry figure over the receivers",
                                  missing="the orientation result carries no per-receiver "
                                  "geometry figure"))
    checks.append(_mc_check(result, tol, names))
    c, t = reference_check(result.get("reference_checks") or result.get("control_checks"), tol,
                           "no independent reference points in the session (control points "
                           "enter the adjustment and are judged by its residuals)")
    checks.append(c)
    if t:
        tables.append(t)
    ids = list(cal.get("transmitter_ids") or result.get("transmitter_ids") or [])
    trs = cal.get("transmitters") or result.get("transmitters") or []
    tables.insert(0, {"id": "transmitters", "title": "Transmitter poses (centre in the global "
                      "frame)",
                      "columns": [{"key": "transmitter", "label": "Transmitter"},
                                  {"key": "cx", "label": "centre x", "unit": "mm"},
                                  {"key": "cy", "label": "centre y", "unit": "mm"},
                                  {"key": "cz", "label": "centre z", "unit": "mm"},
                                  {"key": "scx", "label": "σ cx", "unit": "mm"},
                                  {"key": "scy", "label": "σ cy", "unit": "mm"},
                                  {"key": "scz", "label": "σ cz", "unit": "mm"},
                                  {"key": "s_T", "label": "max σ T", "unit": "mm"},
                                  {"key": "s_rot", "label": "max σ rot", "unit": "µrad"}],
                      "rows": _transmitter_rows(trs, ids, cov), "total_rows": len(trs),
                      "note": "centre = −Rᵀ T; σ from the pose covariance."})
    tables.insert(1, _parameter_table(names, arr(result.get("parameters"), 1), sig,
                                      result.get("monte_carlo"), title="Pose parameters",
                                      unit_of=lambda n: "rad" if ".rot_" in n else "mm"))
    summary = {"n_transmitters": len(trs), "n_receivers": result.get("n_receivers"),
               "n_observations": result.get("n_observations"),
               "variance_factor": num(result.get("variance_factor")),
               "dof": result.get("dof"), "iterations": result.get("iterations"),
               "datum": cal.get("datum") if isinstance(cal.get("datum"), str)
               else (cal.get("datum") or {}).get("description")}
    return checks, tables, summary, []


def _wmps_measure(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
                  ) -> tuple[list, list, dict, list]:
    tables: list[dict] = []
    notes = list(result.get("notes") or [])
    cal = ctx.get("calibration")
    status = result.get("status")
    ok = (np.asarray([s == "ok" for s in status], bool) if status is not None
          else np.zeros(0, bool))
    checks = [_calibration_used({**(result.get("calibration_version") or {}),
                                 **({"status": cal.get("status")} if cal else {})}),
              _points_solved(status, ok), _status_convergence(status)]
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
    checks.append(_w_check(result, tol, plots=("residuals", "histogram"), mask=ok))
    rej = arr(result.get("rejected"))
    used = arr(result.get("weights"))
    n_used = None if used is None else int(np.sum(used > 0) + (0 if rej is None else rej.sum()))
    checks.append(_rejections({"rejected": None}, tol, n_obs=n_used,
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
    checks.append(_calibration_sigma_check(cal, tol, wmps=True))
    geom = arr(result.get("geometry"), 1)
    checks.append(_geometry_check(None if geom is None else geom[ok], tol["max_pdop"],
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
    wp = _worst_points(res2, geom, ok, "geometry figure")
    if wp:
        tables.append(wp)
    summary = {"n_points": int(ok.size), "n_ok": int(ok.sum()),
               "n_transmitters": len(result.get("transmitter_ids") or []),
               "method": result.get("method"), "weight_rule": result.get("weight_rule"),
               "calibration_version": (result.get("calibration_version") or {}).get("number"),
               "includes_calibration_covariance": result.get("includes_calibration_covariance"),
               "median_geometry": num(np.nanmedian(geom[ok])) if geom is not None and ok.any()
               else None}
    summary.update(_u3d_summary(arr(result.get("covariance"), 3), ok))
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


KINDS = {"multilateration.selfcal": _selfcal, "multilateration.measure": _measure,
         "multilateration.plan": _plan, "wmps.orientation": _wmps_orientation,
         "wmps.measure": _wmps_measure}

KIND_TITLES = {"multilateration.selfcal": "Multilateration self-calibration",
               "multilateration.measure": "Multilateration measurement",
               "multilateration.plan": "Multilateration layout plan",
               "wmps.orientation": "wMPS orientation calibration",
               "wmps.measure": "wMPS measurement"}


def normalise(kind: str, result: Mapping[str, Any]) -> dict[str, Any]:
    """A shallow copy of an engine result with the keys the checks and plots read.

    Engines differ in layout (e.g. the wMPS orientation result nests residuals and data
    snooping); this maps each known layout onto: residuals, standardised_residuals, rejected,
    alpha, critical_value, max_standardised_residual, convergence [{iteration, cost,
    step_norm}], parameter_names, covariance, pdop.
    """
    r = dict(result)
    if kind == "multilateration.plan" and "pdop" not in r and "target_pdop" in r:
        r["pdop"] = r["target_pdop"]
    res = r.get("residuals")
    if isinstance(res, dict):  # wMPS orientation: {"angle", "angle_w", "control", ...}
        r["residuals"] = res.get("angle")
        r["standardised_residuals"] = res.get("angle_w")
        ws = [arr(res.get(k)) for k in ("angle_w", "control_w", "scale_bar_w")]
        ws = [np.abs(w[np.isfinite(w)]) for w in ws if w is not None and w.size]
        ws = [w for w in ws if w.size]
        if ws and r.get("max_standardised_residual") is None:
            r["max_standardised_residual"] = float(max(w.max() for w in ws))
        r["control_residuals"] = res.get("control")
        r["control_w"] = res.get("control_w")
        r["scale_bar_residuals"] = res.get("scale_bar")
        r["scale_bar_w"] = res.get("scale_bar_w")
    ds = r.get("data_snooping")
    if isinstance(ds, dict):
        for k in ("alpha", "critical_value", "rejected"):
            r.setdefault(k, ds.get(k))
    if "convergence" not in r and r.get("cost_history"):
        r["convergence"] = [{"iteration": i, "cost": c, "step_norm": None}
                            for i, c in enumerate(r["cost_history"])]
    cal = r.get("calibration")
    if isinstance(cal, dict):
        r.setdefault("parameter_names", cal.get("parameter_names"))
        r.setdefault("covariance", cal.get("covariance"))
        r.setdefault("transmitter_ids", cal.get("transmitter_ids"))
        r.setdefault("transmitters", cal.get("transmitters"))
    return r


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


def build_job_report(kind: str, result: Mapping[str, Any],
                     tolerances: Mapping[str, Any] | None = None,
                     context: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON report of a finished job, without provenance / figures (added by render).

    ``context`` may carry ``calibration`` (the version used: status, number,
    parameter_names, covariance) and ``stations`` (n, 3) mm for measurements.
    """
    tol, notes = resolve_tolerances(tolerances)
    fn = KINDS.get(kind)
    if fn is None:
        checks = [not_applicable(c, f"no QA rules for job kind {kind!r}") for c in CHECK_ORDER]
        tables, summary, more = [], {}, []
    else:
        checks, tables, summary, more = fn(normalise(kind, result), tol, context or {})
    return {"report_type": "job", "kind": kind, "title": KIND_TITLES.get(kind, kind),
            "verdict": _verdict(checks), "checks": checks, "summary": jsonable(summary),
            "tables": jsonable(tables), "tolerances": tol, "notes": notes + list(more)}


# --------------------------------------------------------------------------- versions
def version_stations(v: Mapping[str, Any]) -> tuple[list[str], np.ndarray | None,
                                                    np.ndarray | None]:
    """(ids, positions (n, 3) mm, sigmas (n, 3) mm) of a version's stations / transmitter
    centres; accepts a version dict (parameters + covariance) or a history item with
    ``stations`` / ``sigmas`` (and optional ``station_ids``)."""
    if "stations" in v and "parameters" not in v:
        pos = arr(v.get("stations"), 2)
        sg = arr(v.get("sigmas"), 2)
        ids = list(v.get("station_ids") or [f"B{i + 1}" for i in range(len(pos or []))])
        return ids, pos, sg
    p = v.get("parameters") or {}
    cov = arr(v.get("covariance"), 2)
    names = list(v.get("parameter_names") or p.get("parameter_names") or [])
    if "transmitters" in p:
        ids = list(p.get("transmitter_ids") or [])
        cs, ss = [], []
        for i, tr in enumerate(p["transmitters"]):
            R, T = arr(tr.get("R"), 2), arr(tr.get("T"), 1)
            cs.append(-R.T @ T)
            if cov is not None and cov.shape[0] >= 6 * (i + 1):
                cc = transmitter_centre_cov(R, T, cov[6 * i:6 * i + 6, 6 * i:6 * i + 6])
                ss.append(np.sqrt(np.clip(np.diag(cc), 0, None)))
            else:
                ss.append(np.full(3, np.nan))
        return ids, np.array(cs) if cs else None, np.array(ss) if ss else None
    pos = arr(p.get("stations"), 2)
    ids = list(p.get("station_ids") or [f"B{i + 1}" for i in range(0 if pos is None
                                                                     else len(pos))])
    if pos is None:
        return ids, None, None
    sg = np.zeros_like(pos)
    if cov is not None and len(names) == cov.shape[0]:
        d = np.sqrt(np.clip(np.diag(cov), 0, None))
        for k, n in enumerate(names):
            si = station_index(n)
            if si and si[0] > 0:
                sg[si[0] - 1, si[1]] = d[k]
    return ids, pos, sg


def _drift(version: Mapping[str, Any], history: Sequence[Mapping[str, Any]] | None,
           tol: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    if not history:
        return not_applicable("drift", "no earlier version to compare with",
                              comparison="<=", threshold=tol["max_en"]), None
    this_n = version.get("number")
    prev = [h for h in history if h.get("number") is not None and this_n is not None
            and h["number"] < this_n]
    if not prev:
        return not_applicable("drift", "no earlier version to compare with",
                              comparison="<=", threshold=tol["max_en"]), None
    p = max(prev, key=lambda h: h["number"])
    ids, pos, sg = version_stations(version)
    pids, ppos, psg = version_stations(p)
    if pos is None or ppos is None:
        return not_applicable("drift", "station positions missing in a version",
                              comparison="<=", threshold=tol["max_en"]), None
    rows = []
    for i, sid in enumerate(ids):
        if sid not in pids:
            continue
        j = pids.index(sid)
        d = pos[i] - ppos[j]
        nd = float(np.linalg.norm(d))
        s2 = (np.nan_to_num(sg[i]) ** 2 if sg is not None else np.zeros(3)) + (
            np.nan_to_num(psg[j]) ** 2 if psg is not None else np.zeros(3))
        u = float(np.sqrt(d**2 @ s2) / nd) if nd > 0 else float(np.sqrt(s2.mean()))
        U = 2 * u
        rows.append({"station": sid, "dx": num(d[0]), "dy": num(d[1]), "dz": num(d[2]),
                     "drift": nd, "expanded_uncertainty": U if U > 0 else None,
                     "en": nd / U if U > 0 else None})
    ens = [r["en"] for r in rows if r["en"] is not None]
    table = {"id": "drift", "title": f"Change since version {p['number']}",
             "columns": [{"key": "station", "label": "Station"},
                         {"key": "dx", "label": "Δx", "unit": "mm"},
                         {"key": "dy", "label": "Δy", "unit": "mm"},
                         {"key": "dz", "label": "Δz", "unit": "mm"},
                         {"key": "drift", "label": "|Δ|", "unit": "mm"},
                         {"key": "expanded_uncertainty", "label": "U (k=2)", "unit": "mm"},
                         {"key": "en", "label": "|Δ| / U"}],
             "rows": rows, "total_rows": len(rows),
             "note": "Same datum assumed; datum-fixed coordinates have σ = 0."}
    worst = max(rows, key=lambda r: r["en"] or 0) if rows else None
    c = compare("drift", max(ens) if ens else None, tol["max_en"], what="largest |Δ|/U",
                fail_status="warn", plots=["drift"],
                details={"previous_version": p["number"],
                         "worst_station": worst["station"] if worst else None,
                         "max_drift": max((r["drift"] for r in rows), default=None)},
                missing_reason="no sigmas to judge the drift")
    if c["status"] == "warn":
        c["reason"] = (f"station {worst['station'] if worst else '?'} moved significantly "
                       f"since version {p['number']} (|Δ|/U = {fmt(c['value'])}); the new "
                       "version reflects the move")
    return c, table


def build_version_report(version: Mapping[str, Any],
                         history: Sequence[Mapping[str, Any]] | None = None,
                         tolerances: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON report of a calibration version (stored fields + optional history)."""
    tol, notes = resolve_tolerances(tolerances)
    kind = version.get("kind") or "unknown"
    rs = version.get("residual_stats") or {}
    job = version.get("job_id")
    see = f"see the producing job's report ({job})" if job else "see the producing job's report"
    checks = [not_applicable("convergence",
                             f"a version is stored from a finished adjustment; {see}")]
    checks.append(global_test_check(version.get("variance_factor"), version.get("dof"),
                                    tol["global_test_alpha"]))
    solver = version.get("solver") or {}
    alpha = num((solver.get("settings") or {}).get("alpha"))
    crit = num(rs.get("critical_value"))
    if crit is None and alpha:
        crit = float(stats.norm.ppf(1 - alpha / 2))
    checks.append(_w_check({"max_standardised_residual": rs.get("max_standardised_residual"),
                            "critical_value": crit, "alpha": alpha}, tol, plots=()))
    checks.append(_rejections({"rejected": [None] * int(rs.get("n_rejected") or 0)
                               if "n_rejected" in rs else None}, tol,
                              n_obs=rs.get("n_observations")))
    checks[-1]["plots"] = []
    cov = arr(version.get("covariance"), 2)
    names = list(version.get("parameter_names") or [])
    sig = None if cov is None else np.sqrt(np.clip(np.diag(cov), 0, None))
    wm = kind.startswith("wmps")
    sel = ((lambda n: ".T_" in n) if wm else (lambda n: (station_index(n) or (0, 0))[0] > 0))
    checks.append(_parameter_sigma_check(names, sig, tol["max_parameter_sigma"], selector=sel,
                                         label="transmitter translation" if wm
                                         else "station coordinate"))
    checks.append(not_applicable("geometry", f"target geometry is not stored with a version; "
                                 f"{see}"))
    checks.append(not_applicable("monte_carlo", "Monte Carlo figures are not stored with a "
                                 f"version; {see}") if "mc_max_deviation" not in rs else
                  compare("monte_carlo", num(rs["mc_max_deviation"]), tol["mc_ratio_band"]))
    checks.append(not_applicable("reference_points", "a calibration version has no "
                                 "reference-point comparison"))
    dc, dt = _drift(version, history, tol)
    checks.append(dc)
    p = version.get("parameters") or {}
    tables: list[dict] = []
    if wm:
        tables.append({"id": "transmitters", "title": "Transmitter centres",
                       "columns": [{"key": "transmitter", "label": "Transmitter"},
                                   {"key": "cx", "label": "centre x", "unit": "mm"},
                                   {"key": "cy", "label": "centre y", "unit": "mm"},
                                   {"key": "cz", "label": "centre z", "unit": "mm"},
                                   {"key": "scx", "label": "σ cx", "unit": "mm"},
                                   {"key": "scy", "label": "σ cy", "unit": "mm"},
                                   {"key": "scz", "label": "σ cz", "unit": "mm"},
                                   {"key": "s_T", "label": "max σ T", "unit": "mm"},
                                   {"key": "s_rot", "label": "max σ rot", "unit": "µrad"}],
                       "rows": _transmitter_rows(p.get("transmitters") or [],
                                                 p.get("transmitter_ids") or [], cov),
                       "total_rows": len(p.get("transmitters") or []), "note": None})
    else:
        tables.append(_stations_table(p, sig, names))
    values = _values_for(names, p, wm)
    tables.append(_parameter_table(names, values, sig, None,
                                   unit_of=(lambda n: "rad" if ".rot_" in n else "mm") if wm
                                   else (lambda n: "mm")))
    if dt:
        tables.append(dt)
    hist_rows = []
    for h in sorted(history or [], key=lambda h: h.get("number") or 0):
        hist_rows.append({"number": h.get("number"), "status": h.get("status"),
                          "created_at": str(h.get("created_at")) if h.get("created_at")
                          else None, "variance_factor": num(h.get("variance_factor"))})
    if hist_rows:
        tables.append({"id": "history", "title": "Versions of this network",
                       "columns": [{"key": "number", "label": "Version"},
                                   {"key": "status", "label": "Status"},
                                   {"key": "created_at", "label": "Created"},
                                   {"key": "variance_factor", "label": "s0²"}],
                       "rows": hist_rows, "total_rows": len(hist_rows), "note": None})
    datum = version.get("datum")
    summary = {"network_id": version.get("network_id"), "number": version.get("number"),
               "status": version.get("status"), "kind": kind,
               "variance_factor": num(version.get("variance_factor")), "dof": version.get("dof"),
               "n_parameters": len(names),
               "datum": datum if isinstance(datum, str) else (datum or {}).get("description")
               or (datum or {}).get("type"),
               "content_sha256": version.get("content_sha256"),
               "n_versions_in_history": len(history or [])}
    return {"report_type": "calibration_version", "kind": kind,
            "title": f"Calibration version {version.get('number')} ({KIND_TITLES.get(kind, kind)})",
            "verdict": _verdict(checks), "checks": checks, "summary": jsonable(summary),
            "tables": jsonable(tables), "tolerances": tol, "notes": notes}


def _values_for(names: Sequence[str], p: Mapping[str, Any], wmps: bool) -> np.ndarray | None:
    """Values of the named parameters from a stored calibration dict (mm / rad)."""
    if wmps:
        return None  # pose parameters are increments about the stored pose (zero at it)
    st, home = arr(p.get("stations"), 2), arr(p.get("home"), 1)
    if st is None:
        return None
    out = []
    for n in names:
        si = station_index(n)
        if si is None:
            out.append(np.nan)
        elif si[0] == 0:
            out.append(home[si[1]] if home is not None else np.nan)
        else:
            out.append(st[si[0] - 1, si[1]])
    return np.array(out)


def iter_figures(report: Mapping[str, Any]) -> Iterable[str]:
    """Plot ids the checks refer to."""
    for c in report.get("checks", []):
        yield from c.get("plots", [])
