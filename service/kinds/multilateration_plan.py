"""Multilateration layout planning (``multilateration.plan``): predicted uncertainty and PDOP
of a nominal layout, optionally side by side with alternatives.

Runner :func:`run_plan`, checks :func:`plan_checks`, figures :func:`figures`,
:func:`normalise` (the plan's target PDOP is its PDOP).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from metrology import multilateration as ml
from metrology.errors import GeometryError, MetrologyError
from schemas.sessions import MultilaterationPlanData
from service.kinds.base import JobContext, JobKind, Outcome
from service.reports import checks as C
from service.reports import figures as F
from service.reports.checks.adjustment import (
    mc_check,
    parameter_sigma_check,
)
from service.reports.checks.common import (
    arr,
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
    values_for,
)
from service.usecases.runners.common import (
    UNITS,
    wire_fields,
)

_PLAN_FIELDS = {"stations": "data.stations[].nominal", "targets": "data.targets",
                "sigma": "data.sigma", "volume": "data.volume"}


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
    checks.append(geometry_check(pdop_of(result, "targets"), tol["max_pdop"], what="PDOP",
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


def normalise(result: dict[str, Any]) -> dict[str, Any]:
    """The plan's PDOP at its targets is the PDOP the checks and figures read."""
    if "pdop" not in result and "target_pdop" in result:
        result["pdop"] = result["target_pdop"]
    return result


def _layout_comparison_fig(result: Mapping[str, Any], notes: list[str]) -> F.Figure | None:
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
        return scale * F._column(rows, key)

    return F._fig("layout_comparison", "Layouts side by side",
                  "Left: predicted σ of every system parameter per layout (µm, datum frame of "
                  "each layout); right: the targets' predicted 3-D σ (bar RMS, tick max, µm) "
                  "and the share of the working volume in the optimal zone.",
                  lambda: P.plot_layout_comparison(names, pn[0] if same else None, sig,
                                                   col("target_sigma_rms"),
                                                   col("target_sigma_max"),
                                                   col("zone_fraction", 100.0)), notes)


def figures(result: Mapping[str, Any], tol: Mapping[str, Any], context: Mapping[str, Any],
            notes: list[str]) -> list[F.Figure | None]:
    """Layout, predicted parameter uncertainty and correlations, PDOP map and target PDOP,
    the layouts side by side (with alternatives), convergence."""
    figs = (F.network_layout_figs(result, notes)
            + F.network_volume_figs(result, tol, context, notes))
    if result.get("comparison"):
        figs.append(_layout_comparison_fig(result, notes))
    return figs + F.network_convergence_figs(result, notes)


KIND = JobKind(name="multilateration.plan", family="multilateration",
               title="Multilateration layout plan", run=run_plan, checks=plan_checks,
               figures=figures, normalise=normalise)
