"""The JSON report of a finished job: normalise the engine result, run the kind's checks.

:data:`KINDS` maps each job kind to its checks (:mod:`.multilateration`, :mod:`.wmps`);
:func:`normalise` maps the engines' result layouts onto the keys checks and figures read.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from service.reports.checks import multilateration, wmps
from service.reports.checks.common import (
    CHECK_ORDER,
    KIND_TITLES,
    arr,
    jsonable,
    not_applicable,
    resolve_tolerances,
    verdict,
)

KINDS = {"multilateration.selfcal": multilateration.selfcal_checks,
         "multilateration.measure": multilateration.measurement_checks,
         "multilateration.plan": multilateration.plan_checks,
         "wmps.orientation": wmps.orientation_checks,
         "wmps.measure": wmps.measurement_checks,
         "wmps.import": wmps.import_checks}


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
            "verdict": verdict(checks), "checks": checks, "summary": jsonable(summary),
            "tables": jsonable(tables), "tolerances": tol, "notes": notes + list(more)}


def iter_figures(report: Mapping[str, Any]) -> Iterable[str]:
    """Plot ids the checks refer to."""
    for c in report.get("checks", []):
        yield from c.get("plots", [])

