"""Which figures a report shows, per job kind and for calibration versions.

:func:`job_figures` draws the figures a job kind picks (each kind's ``figures`` in
:mod:`service.kinds`) plus the reference-point figure; :func:`version_figures` those of a
calibration version. The building blocks the kinds share live here (:func:`_fig`, the
network figures of self-calibration and plan, wMPS angle residuals, ...); plots are drawn
with :mod:`service.reports.plots` (imported lazily: checks stay usable without matplotlib).
A figure that fails to draw is left out and the report's notes say so.
:mod:`service.reports.render` assembles the HTML / PDF around them.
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
    """All figures of a job report and notes (subsampling, failures): the kind's own
    (:attr:`service.kinds.base.JobKind.figures`), then the reference-point figure."""
    from service.kinds.registry import find_kind

    notes: list[str] = []
    tol = report["tolerances"]
    figs: list[Figure | None] = []
    result = C.normalise(kind, result)
    job_kind = find_kind(kind)
    if job_kind is not None:
        figs += job_kind.figures(result, tol, context, notes)
    figs += _reference_fig(result, tol, notes)
    return [f for f in figs if f is not None], notes


# ------------------------------------------- figures the multilateration network kinds share
def network_station_ids(result: Mapping[str, Any]) -> list[str]:
    """Station ids of a self-calibration / plan result (B1, B2, ... if it names none)."""
    st = C.arr(result.get("stations"), 2)
    return list(result.get("station_ids") or [f"B{i + 1}" for i in range(len(st or []))])


def network_layout_figs(result: Mapping[str, Any], notes: list[str]) -> list[Figure | None]:
    """The layout of a self-calibration / plan: stations, home point, targets by PDOP."""
    from service.reports import plots as P

    st = C.arr(result.get("stations"), 2)
    tg = C.arr(result.get("targets"), 2)
    pd = C.arr(result.get("pdop", result.get("target_pdop")), 1)
    home = C.arr(result.get("home"), 1)
    ids = network_station_ids(result)
    if st is None:
        return []
    return [_fig("layout", "Layout: stations and targets",
                 "Stations (triangles), home point (star) and targets coloured by "
                 "their PDOP; datum frame, mm.",
                 lambda: P.plot_layout(st, ids, tg, pd, home=home,
                                       title="Layout"), notes)]


def network_volume_figs(result: Mapping[str, Any], tol: Mapping[str, Any],
                        context: Mapping[str, Any], notes: list[str]) -> list[Figure | None]:
    """Parameter uncertainty and correlations, the PDOP map of the working volume and the
    PDOP at the targets of a self-calibration / plan."""
    from service.reports import plots as P

    figs: list[Figure | None] = []
    names = list(result.get("parameter_names") or [])
    st = C.arr(result.get("stations"), 2)
    tg = C.arr(result.get("targets"), 2)
    pd = C.arr(result.get("pdop", result.get("target_pdop")), 1)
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
    return figs


def network_convergence_figs(result: Mapping[str, Any], notes: list[str]
                             ) -> list[Figure | None]:
    """Levenberg–Marquardt cost and step per iteration, if the result records them."""
    from service.reports import plots as P

    if not result.get("convergence"):
        return []
    return [_fig("convergence", "Convergence",
                 "Levenberg–Marquardt cost and step size per iteration.",
                 lambda: P.plot_convergence(result["convergence"]), notes)]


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
    from service.kinds.registry import family_of

    ids, pos, _sg = C.version_stations(version)
    wm = family_of(str(version.get("kind", ""))) == "wmps"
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
