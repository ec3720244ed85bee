"""The JSON report of a finished job: normalise the engine result, run the kind's checks.

The checks of each job kind live with the kind (:mod:`service.kinds`, looked up in
:data:`service.kinds.registry.KINDS`); :func:`normalise` maps the engines' result layouts
onto the keys checks and figures read.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from service.reports.checks.common import (
    CHECK_ORDER,
    arr,
    check,
    jsonable,
    not_applicable,
    resolve_tolerances,
    verdict,
)


def normalise(kind: str, result: Mapping[str, Any]) -> dict[str, Any]:
    """A shallow copy of an engine result with the keys the checks and plots read.

    Engines differ in layout (e.g. the wMPS orientation result nests residuals and data
    snooping); this maps each known layout onto: residuals, standardised_residuals, rejected,
    alpha, critical_value, max_standardised_residual, convergence [{iteration, cost,
    step_norm}], parameter_names, covariance, pdop; then the kind's own
    :attr:`~service.kinds.base.JobKind.normalise`, if it has one.
    """
    from service.kinds.registry import find_kind

    r = dict(result)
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
    job_kind = find_kind(kind)
    if job_kind is not None and job_kind.normalise is not None:
        r = job_kind.normalise(r)
    return r


def build_job_report(kind: str, result: Mapping[str, Any],
                     tolerances: Mapping[str, Any] | None = None,
                     context: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON report of a finished job, without provenance / figures (added by render).

    ``context`` may carry ``calibration`` (the version used: status, number,
    parameter_names, covariance) and ``stations`` (n, 3) mm for measurements.
    """
    from service.kinds.registry import find_kind, kind_title

    tol, notes = resolve_tolerances(tolerances)
    job_kind = find_kind(kind)
    if job_kind is None:
        checks = [not_applicable(c, f"no QA rules for job kind {kind!r}") for c in CHECK_ORDER]
        tables, summary, more = [], {}, []
    else:
        checks, tables, summary, more = job_kind.checks(normalise(kind, result), tol,
                                                        context or {})
    return {"report_type": "job", "kind": kind, "title": kind_title(kind),
            "verdict": verdict(checks), "checks": checks, "summary": jsonable(summary),
            "tables": jsonable(tables), "tolerances": tol, "notes": notes + list(more)}


#: Why a job failed, as a report explains it (job.error["reason"] -> what it means).
FAILURE_HINTS = {
    "no_plausible_solution": "no start value led to a solution the data support; the session "
                             "is not stored as a calibration",
    "degenerate_geometry": "the layout cannot determine the unknowns (e.g. stations or "
                           "targets in a plane, too few of them)",
    "time_limit": "the computation did not finish within the job time limit",
    "too_many_attempts": "the job was started too often without finishing (workers died)",
    "internal_error": "the service failed while computing; the message names the error",
}


def build_failed_job_report(kind: str, error: Mapping[str, Any] | None,
                            tolerances: Mapping[str, Any] | None = None, *,
                            attempts: int | None = None) -> dict[str, Any]:
    """The JSON report of a failed job: verdict FAIL, a ``computation`` check with the
    failure's reason and message (``job.error``), every other check not applicable."""
    tol, notes = resolve_tolerances(tolerances)
    err = dict(error or {})
    reason = str(err.get("reason") or "unknown")
    message = str(err.get("message") or "the job failed without a message")
    hint = FAILURE_HINTS.get(reason)
    comp = check("computation", "fail", value=reason, comparison="none",
                 reason=f"{reason}: {message}" + (f" ({hint})" if hint else ""),
                 details={"reason": reason, "message": message, "field": err.get("field"),
                          "attempts": attempts}, title="Computation")
    checks = [comp] + [not_applicable(c, "not evaluated: the job failed before its result "
                                         "could be checked") for c in CHECK_ORDER]
    from service.kinds.registry import kind_title

    title = f"{kind_title(kind)} – job failed"
    return {"report_type": "job", "kind": kind, "title": title, "verdict": verdict(checks),
            "checks": checks, "summary": jsonable({"status": "failed", "reason": reason,
                                                   "field": err.get("field"),
                                                   "attempts": attempts}),
            "tables": [], "tolerances": tol,
            "notes": [*notes, "No result, calibration version or figures exist for a failed "
                              "job; fix the session (or the reason above) and upload again."]}


def iter_figures(report: Mapping[str, Any]) -> Iterable[str]:
    """Plot ids the checks refer to."""
    for c in report.get("checks", []):
        yield from c.get("plots", [])

