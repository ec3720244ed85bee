"""Which figures a report shows, per job kind and for calibration versions.

:func:`job_figures` and :func:`version_figures` pick the plots that fit the data of a job
result / version and draw them with :mod:`service.reports.plots` (imported lazily: checks
stay usable without matplotlib). A figure that fails to draw is left out and the report's
notes say so. :mod:`service.reports.render` assembles the HTML / PDF around them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from metrology.adjustment.coverage import (
    PROBABILITY,
    coverage_dof,
    coverage_factor,
    welch_satterthwaite,
)
from service.reports import checks as C

log = logging.getLogger(__name__)

Figure = tuple[dict[str, Any], str]  # (FigureInfo dict, svg)


def _fig(pid: str, title: str, caption: str, fn: Callable[[], str], notes: list[str],
         shown: int | None = None, total: int | None = None) -> Figure | None:
    try:
        svg = fn()
    except Exception as exc:  # a plot bug must not lose the job; the report says so
        log.exception("report figure %s failed", pid)
        notes.append(f"figure '{pid}' could not be drawn: {exc.__class__.__name__}: {exc}")
        return None
    info = {"id": pid, "title": title, "caption": caption, "points_shown": shown,
            "points_total": total, "subsampled": bool(total and shown is not None
                                                      and shown < total)}
    return info, svg


def _centres(transmitters: Sequence[Mapping[str, Any]]) -> np.ndarray | None:
    cs = []
    for tr in transmitters or []:
        R, T = C.arr(tr.get("R"), 2), C.arr(tr.get("T"), 1)
        if R is None or T is None:
            return None
        cs.append(-R.T @ T)
    return np.array(cs) if cs else None


def _box(points: np.ndarray | None, stations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    P = points[np.isfinite(points).all(axis=1)] if points is not None else np.zeros((0, 3))
    base = P if len(P) else stations
    lo, hi = base.min(axis=0), base.max(axis=0)
    pad = np.maximum(0.08 * (hi - lo), 50.0)
    return lo - pad, hi + pad


def _best_point(stations: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The lowest-PDOP node of a 25³ grid over the box [lo, hi] (mm)."""
    axes = [np.linspace(lo[i], hi[i], 25) for i in range(3)]
    G = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    v = C.pdop_values(G, stations)
    return G[int(np.nanargmin(np.where(np.isfinite(v), v, np.inf)))]


def _column(rows: Sequence[Mapping[str, Any]], key: str) -> np.ndarray:
    """``key`` of every row as floats, NaN where missing or not a finite number."""
    return np.array([np.nan if C.num(r.get(key)) is None else C.num(r.get(key))
                     for r in rows], float)


def _rejected_mask(result: Mapping[str, Any], shape: tuple[int, ...]) -> np.ndarray:
    mask = np.zeros(shape, bool)
    for r in result.get("rejected") or []:
        if not isinstance(r, dict):
            continue
        j, s = r.get("target"), r.get("station")
        if isinstance(j, int) and 0 <= j < shape[0]:
            if isinstance(s, int) and 0 <= s < shape[1]:
                mask[j, s] = True
            elif s is None:
                mask[j, :] = True
    return mask


def _common_param_figs(names: list[str], sig: np.ndarray | None, cov: np.ndarray | None,
                       tol: Mapping[str, Any], mc: Mapping[str, Any] | None, notes: list[str],
                       select: Callable[[str], bool] | None = None, what: str = "parameter",
                       ) -> list[Figure | None]:
    from service.reports import plots as P

    out: list[Figure | None] = []
    if sig is not None and len(names) == sig.size:
        idx = [k for k, n in enumerate(names) if select is None or select(n)]
        s_mc = C.arr((mc or {}).get("sigmas"), 1)
        mcv = s_mc[idx] if s_mc is not None and s_mc.size == sig.size else None
        out.append(_fig("sigmas", "Parameter uncertainty",
                        f"Standard deviation of each {what} (µm, linearised"
                        + (", with Monte Carlo" if mcv is not None else "")
                        + "); dashed: the network's tolerance.",
                        lambda: P.plot_sigmas([names[k] for k in idx], sig[idx],
                                              limit=tol["max_parameter_sigma"], mc=mcv,
                                              title="Parameter uncertainty"), notes))
    if cov is not None and cov.shape[0] == len(names) and len(names) > 1:
        out.append(_fig("correlation", "Parameter correlations",
                        "Correlation coefficients of the estimated parameters (from the "
                        "covariance matrix).",
                        lambda: P.plot_correlation(names, C.correlation(cov)), notes))
    return out


def job_figures(kind: str, result: Mapping[str, Any], report: Mapping[str, Any],
                context: Mapping[str, Any]) -> tuple[list[Figure], list[str]]:
    """All figures of a job report and notes (subsampling, failures)."""
    from service.reports import plots as P

    notes: list[str] = []
    tol = report["tolerances"]
    figs: list[Figure | None] = []
    result = C.normalise(kind, result)
    names = list(result.get("parameter_names") or [])
    if kind in ("multilateration.selfcal", "multilateration.plan"):
        st = C.arr(result.get("stations"), 2)
        tg = C.arr(result.get("targets"), 2)
        pd = C.arr(result.get("pdop", result.get("target_pdop")), 1)
        home = C.arr(result.get("home"), 1)
        ids = list(result.get("station_ids") or [f"B{i + 1}" for i in range(len(st or []))])
        if st is not None:
            figs.append(_fig("layout", "Layout: stations and targets",
                             "Stations (triangles), home point (star) and targets coloured by "
                             "their PDOP; datum frame, mm.",
                             lambda: P.plot_layout(st, ids, tg, pd, home=home,
                                                   title="Layout"), notes))
        if kind == "multilateration.selfcal":
            v, w = C.arr(result.get("residuals"), 2), C.arr(result.get("standardised_residuals"),
                                                            2)
            crit = C.num(result.get("critical_value"))
            if v is not None:
                rej = _rejected_mask(result, v.shape)
                figs.append(_fig("residuals", "Residuals per station",
                                 "Left: residuals v = observed − computed (µm); right: Baarda's "
                                 "standardised residuals w with the critical value; × = "
                                 "rejected by data snooping.",
                                 lambda: P.plot_residuals(v, w, ids, critical=crit,
                                                          rejected=rej), notes))
            if w is not None:
                figs.append(_fig("histogram", "Distribution of standardised residuals",
                                 "Histogram of w with the standard normal density it should "
                                 "follow; dashed: critical value.",
                                 lambda: P.plot_histogram(w.ravel(), critical=crit), notes))
        sig = C.sigmas_from(result)
        cov = C.arr(result.get("covariance"), 2)
        figs += _common_param_figs(names, sig, cov, tol, result.get("monte_carlo"), notes)
        if st is not None:
            pm = result.get("pdop_map") or {}
            if pm.get("x") and pm.get("y") and pm.get("z"):
                lo = np.array([min(pm["x"]), min(pm["y"]), min(pm["z"])], float)
                hi = np.array([max(pm["x"]), max(pm["y"]), max(pm["z"])], float)
            else:
                lo, hi = _box(tg, st)
            zone = result.get("zone") or {}
            zt = C.num(zone.get("threshold")) or C.num(context.get("pdop_threshold"))
            centre = _best_point(st, lo, hi)
            figs.append(_fig("pdop_map", "PDOP map",
                             "PDOP in two slices through the working volume, crossing at its "
                             f"lowest-PDOP point ({', '.join(f'{c:.0f}' for c in centre)}) mm"
                             + (f"; white contour: optimal measuring zone PDOP ≤ {zt:g}"
                                if zt else "")
                             + f"; dashed red: tolerance PDOP ≤ {tol['max_pdop']:g}.",
                             lambda: P.plot_pdop_map(st, lo, hi, zone_threshold=zt,
                                                     tolerance=tol["max_pdop"], centre=centre,
                                                     points=tg), notes))
        if pd is not None:
            figs.append(_fig("geometry", "PDOP at the targets",
                             "PDOP of each target (dimensionless); red above the tolerance.",
                             lambda: P.plot_geometry(pd, limit=tol["max_pdop"],
                                                     point_label="target",
                                                     title="PDOP at the targets"), notes))
        if kind == "multilateration.plan" and result.get("comparison"):
            figs.append(_layout_comparison_fig(result, notes))
        if result.get("convergence"):
            figs.append(_fig("convergence", "Convergence",
                             "Levenberg–Marquardt cost and step size per iteration.",
                             lambda: P.plot_convergence(result["convergence"]), notes))
    elif kind == "multilateration.measure":
        figs += _measure_figs(result, context, tol, notes)
    elif kind == "wmps.orientation":
        figs += _wmps_orientation_figs(result, tol, notes)
    elif kind == "wmps.measure":
        figs += _wmps_measure_figs(result, context, tol, notes)
    figs += _reference_fig(result, tol, notes)
    return [f for f in figs if f is not None], notes


def _layout_comparison_fig(result: Mapping[str, Any], notes: list[str]) -> Figure | None:
    """The plan's layouts side by side (the layouts that can be self-calibrated)."""
    from service.reports import plots as P

    plans = {result.get("layout_name", "planned"): result}
    plans.update({a.get("name"): a for a in result.get("alternatives") or []})
    rows = [r for r in result["comparison"].get("rows") or [] if r.get("status", "ok") == "ok"]
    if not rows:
        return None
    names = [r["name"] for r in rows]
    pn = [list(plans.get(n, {}).get("parameter_names") or []) for n in names]
    same = all(p == pn[0] and p for p in pn)
    sig = np.array([C.sigmas_from(plans[n]) for n in names], float) if same else None

    def col(key: str, scale: float = 1.0) -> np.ndarray:
        return scale * _column(rows, key)

    return _fig("layout_comparison", "Layouts side by side",
                "Left: predicted σ of every system parameter per layout (µm, datum frame of "
                "each layout); right: the targets' predicted 3-D σ (bar RMS, tick max, µm) "
                "and the share of the working volume in the optimal zone.",
                lambda: P.plot_layout_comparison(names, pn[0] if same else None, sig,
                                                 col("target_sigma_rms"),
                                                 col("target_sigma_max"),
                                                 col("zone_fraction", 100.0)), notes)


def _reference_fig(result: Mapping[str, Any], tol: Mapping[str, Any], notes: list[str]
                   ) -> list[Figure | None]:
    from service.reports import plots as P

    refs = result.get("reference_checks") or []
    if not refs:
        return []
    ids = [r.get("id") or f"#{r.get('index')}" for r in refs]

    def col(key: str) -> np.ndarray:
        return _column(refs, key)
    return [_fig("reference", "Errors at reference points",
                 "|measured − known| (bars, µm) against the 95 % expanded uncertainty U along "
                 "the error (k from F(0.95; 3, dof), black ticks); E_n annotated; red: E_n "
                 "above the tolerance.",
                 lambda: P.plot_reference(ids, col("error_norm"), col("expanded_uncertainty"),
                                          col("en"), limit=tol["max_en"]), notes)]


def _measure_figs(result: Mapping[str, Any], context: Mapping[str, Any],
                  tol: Mapping[str, Any], notes: list[str]) -> list[Figure | None]:
    from service.reports import plots as P

    figs: list[Figure | None] = []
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
        figs.append(_fig("layout", "Layout: stations and measured points",
                         "Stations of the calibration version used (triangles) and the measured "
                         "points coloured by PDOP; reference points as squares; mm.",
                         lambda: P.plot_layout(st, ids, pts[sel] if pts is not None else None,
                                               pd[sel] if pd is not None else None, home=home,
                                               refs=ref_pts, ref_ids=ref_ids,
                                               point_label="points"), notes,
                         shown=len(sel), total=k))
        lo, hi = _box(pts, st)
        figs.append(_fig("pdop_map", "PDOP map",
                         "PDOP in two slices through the centre of the measured points; "
                         f"dashed red: tolerance PDOP ≤ {tol['max_pdop']:g}.",
                         lambda: P.plot_pdop_map(st, lo, hi, zone_threshold=None,
                                                 tolerance=tol["max_pdop"],
                                                 points=pts[sel] if pts is not None else None),
                         notes, shown=len(sel), total=k))
    if pd is not None:
        ok = np.asarray(result.get("ok") or np.isfinite(pd), bool)
        figs.append(_fig("geometry", "PDOP over the measured points",
                         "PDOP of every solved point (dimensionless); dashed: tolerance.",
                         lambda: P.plot_geometry(pd[ok], limit=tol["max_pdop"],
                                                 title="PDOP over the measured points"), notes))
    return figs


def _wmps_orientation_figs(result: Mapping[str, Any], tol: Mapping[str, Any],
                           notes: list[str]) -> list[Figure | None]:
    from service.reports import plots as P

    figs: list[Figure | None] = []
    cal = result.get("calibration") or result
    trs = cal.get("transmitters") or []
    ids = list(cal.get("transmitter_ids") or [f"T{i + 1}" for i in range(len(trs))])
    cen = _centres(trs)
    rec = C.arr(result.get("receiver_positions", result.get("points")), 2)
    geom = C.arr(result.get("geometry"), 1)
    if cen is not None:
        k = 0 if rec is None else rec.shape[0]
        sel = P.subsample(k)
        figs.append(_fig("layout", "Layout: transmitters and receivers",
                         "Transmitter head centres (triangles) and receiver positions"
                         + (" coloured by the geometry figure" if geom is not None else "")
                         + "; global frame, mm.",
                         lambda: P.plot_layout(cen, ids, rec[sel] if rec is not None else None,
                                               geom[sel] if geom is not None and geom.size == k
                                               else None, station_label="transmitter",
                                               point_label="receivers",
                                               value_label="geometry figure"), notes,
                         shown=len(sel) if k else None, total=k or None))
    figs += _angle_residual_figs(result, ids, notes)
    names = list(cal.get("parameter_names") or result.get("parameter_names") or [])
    cov = C.arr(cal.get("covariance", result.get("covariance")), 2)
    sig = C.sigmas_from({"covariance": cov, "parameter_sigmas": result.get("parameter_sigmas")})
    figs += _common_param_figs(names, sig, cov, tol, result.get("monte_carlo"), notes,
                               select=lambda n: ".T_" in n, what="transmitter translation")
    if result.get("convergence"):
        figs.append(_fig("convergence", "Convergence", "Bundle adjustment cost and step size "
                         "per iteration.", lambda: P.plot_convergence(result["convergence"]),
                         notes))
    if geom is not None:
        figs.append(_fig("geometry", "Geometry figure at the receivers",
                         "PDOP analogue of each receiver (dimensionless); dashed: tolerance.",
                         lambda: P.plot_geometry(geom, limit=tol["max_pdop"],
                                                 label="geometry figure",
                                                 point_label="receiver",
                                                 title="Geometry figure at the receivers"),
                         notes))
    return figs


def _angle_residual_figs(result: Mapping[str, Any], tids: Sequence[str], notes: list[str]
                         ) -> list[Figure | None]:
    """Residual strip + histogram for wMPS angle residuals (k, t, 2) rad."""
    from service.reports import plots as P

    v = C.arr(result.get("residuals"))
    w = C.arr(result.get("standardised_residuals"))
    if v is None or v.ndim != 3:
        return []
    k, t, _ = v.shape
    labels = [f"{tids[i] if i < len(tids) else i + 1}/{p}" for i in range(t) for p in (0, 1)]
    sel = P.subsample(k)
    rej = C.arr(result.get("rejected"))
    rejm = (rej > 0).reshape(k, 2 * t)[sel] if rej is not None and rej.shape == v.shape else None
    crit = C.num(result.get("critical_value"))
    ws = w.reshape(k, 2 * t)[sel] if w is not None and w.shape == v.shape else None
    figs = [_fig("residuals", "Angle residuals per transmitter plane",
                 "Left: scan-angle residuals (µrad) per transmitter/plane; right: standardised "
                 "residuals w with the critical value; × = rejected plane.",
                 lambda: P.plot_residuals(v.reshape(k, 2 * t)[sel], ws, labels, critical=crit,
                                          rejected=rejm, scale=1e6, unit="µrad",
                                          what="transmitter/plane"), notes,
                 shown=len(sel), total=k)]
    if w is not None:
        figs.append(_fig("histogram", "Distribution of standardised residuals",
                         "Histogram of w (all points) with the standard normal density.",
                         lambda: P.plot_histogram(w.ravel(), critical=crit), notes))
    return figs


def _wmps_measure_figs(result: Mapping[str, Any], context: Mapping[str, Any],
                       tol: Mapping[str, Any], notes: list[str]) -> list[Figure | None]:
    from service.reports import plots as P

    figs: list[Figure | None] = []
    tids = list(result.get("transmitter_ids") or [])
    trs = context.get("transmitters") or ((context.get("calibration") or {})
                                          .get("parameters") or {}).get("transmitters") or []
    cen = _centres(trs)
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
        figs.append(_fig("layout", "Layout: transmitters, references and points",
                         "Transmitter head centres (triangles), reference receivers (squares) "
                         "and measured points coloured by the geometry figure; mm.",
                         lambda: P.plot_layout(cen, tids, pts[sel] if pts is not None else None,
                                               geom[sel] if geom is not None else None,
                                               station_label="transmitter",
                                               point_label="points", refs=rpos, ref_ids=rids,
                                               value_label="geometry figure"), notes,
                         shown=len(sel), total=k))
    figs += _angle_residual_figs(result, tids, notes)
    if geom is not None:
        ok = np.isfinite(geom)
        figs.append(_fig("geometry", "Geometry figure over the measured points",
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
        counts = _region_counts(pts, rpos, result.get("status"))
        figs.append(_fig("weights", "Dynamic weights per region",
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


def _region_counts(pts: np.ndarray | None, rpos: np.ndarray | None, status: Any
                   ) -> list[int] | None:
    if pts is None or rpos is None:
        return None
    ok = np.isfinite(pts).all(axis=1)
    d = np.linalg.norm(pts[ok][:, None, :] - rpos[None], axis=-1)
    near = np.argmin(d, axis=1) if d.size else np.zeros(0, int)
    return [int(np.sum(near == i)) for i in range(rpos.shape[0])]


def version_figures(version: Mapping[str, Any], history: Sequence[Mapping[str, Any]] | None,
                    report: Mapping[str, Any]) -> tuple[list[Figure], list[str]]:
    """All figures of a calibration version report and notes (failures)."""
    from service.reports import plots as P

    notes: list[str] = []
    figs: list[Figure | None] = []
    tol = report["tolerances"]
    ids, pos, _sg = C.version_stations(version)
    wm = str(version.get("kind", "")).startswith("wmps")
    p = version.get("parameters") or {}
    if pos is not None:
        home = C.arr(p.get("home"), 1)
        figs.append(_fig("layout", "Layout", ("Transmitter head centres" if wm else
                                              "Stations and home point") + " of this version; mm.",
                         lambda: P.plot_layout(pos, ids, None, None, home=home,
                                               station_label="transmitter" if wm else "station"),
                         notes))
    names = list(version.get("parameter_names") or [])
    cov = C.arr(version.get("covariance"), 2)
    sig = None if cov is None else np.sqrt(np.clip(np.diag(cov), 0, None))
    figs += _common_param_figs(names, sig, cov, tol, None, notes,
                               select=(lambda n: ".T_" in n) if wm else None,
                               what="transmitter translation" if wm else "parameter")
    if history and pos is not None:
        figs.append(_drift_fig(version, history, notes))
    return [f for f in figs if f is not None], notes


def _drift_fig(version: Mapping[str, Any], history: Sequence[Mapping[str, Any]],
               notes: list[str]) -> Figure | None:
    from service.reports import plots as P

    items = {h.get("number"): h for h in history if h.get("number") is not None}
    items[version.get("number")] = version
    nums = sorted(n for n in items if n is not None)
    if len(nums) < 2:
        return None
    ref = nums[0]
    rids, rpos, rsg = C.version_stations(items[ref])
    if rpos is None:
        return None
    dofs = {n: coverage_dof(C.num(items[n].get("variance_factor")), C.num(items[n].get("dof")))
            for n in nums}
    disp = np.full((len(nums), len(rids)), np.nan)
    unc = np.full_like(disp, np.nan)
    for a, n in enumerate(nums):
        ids, pos, sg = C.version_stations(items[n])
        if pos is None:
            continue
        for s, sid in enumerate(rids):
            if sid in ids:
                i = ids.index(sid)
                d = pos[i] - rpos[s]
                nd = float(np.linalg.norm(d))
                e2 = d**2 / nd**2 if nd > 0 else np.full(3, 1 / 3)
                ua2 = float(e2 @ np.nan_to_num(sg[i] if sg is not None else np.zeros(3)) ** 2)
                ub2 = float(e2 @ np.nan_to_num(rsg[s] if rsg is not None else np.zeros(3)) ** 2)
                u = math.sqrt(ua2 + ub2) if nd > 0 else 0.0
                nu = welch_satterthwaite([ua2, ub2], [dofs[n], dofs[ref]]) if u else math.inf
                disp[a, s], unc[a, s] = nd, coverage_factor(PROBABILITY, 1, nu) * u
    return _fig("drift", "Drift timeline", f"Displacement of each station from version {ref} "
                "(µm) with its 95 % expanded uncertainty (Student t at the versions' dof), "
                "per version.",
                lambda: P.plot_drift(nums, rids, disp, unc, ref), notes)
