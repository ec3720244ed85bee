"""Assemble a report: checks (JSON) -> figures (SVG) -> HTML (jinja2) -> PDF (WeasyPrint).

The checks come from :mod:`service.reports.checks`, the choice of figures per job kind from
the kind (:mod:`service.kinds`, via :func:`service.reports.figures.job_figures`); this
module adds provenance, validates the report, renders the HTML template and the PDF, and
returns the artifacts.

Runs in the worker. :func:`render_job_report` is called by
``service.usecases.compute.compute_job``; :func:`render_version_report` by the worker when a
calibration version is created (its artifacts are stored with ``calibration_version_id``).

Two cheap renderings may run in a request: :func:`splice_state` puts a version record's
current state (status, approval, activation, overrides) into a stored version report's HTML
(the ``Record state`` section between ``<!--lvmcal:state-->`` markers), and
:func:`render_failed_job_report` builds the small report of a failed job (no figures).
"""

from __future__ import annotations

import copy
import json
import logging
import time
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path
from typing import Any

import metrology
from schemas.reports import Report
from service.reports import checks as C
from service.reports.figures import Figure, job_figures, version_figures

log = logging.getLogger(__name__)
TEMPLATES = Path(__file__).parent / "templates"
HTML_TYPE = "text/html; charset=utf-8"
PDF_TYPE = "application/pdf"
JSON_TYPE = "application/json"

SESSION_KEYS = ("id", "sha256", "operator", "measured_at", "uploaded_by")


# --------------------------------------------------------------------------- jinja
def _js(v: Any) -> str:
    """Attribute value carrying the exact JSON value of a figure."""
    return json.dumps(v, ensure_ascii=False, allow_nan=False)


def _limit(c: Mapping[str, Any]) -> str:
    op = c.get("comparison")
    if op == "within":
        return f"[{C.fmt(c.get('lower'), c.get('unit'))}, {C.fmt(c.get('upper'), c.get('unit'))}]"
    if op == "is_true":
        return "must hold"
    if c.get("threshold") is None:
        return "–"
    return f"{'≤' if op == '<=' else '≥'} {C.fmt(c.get('threshold'), c.get('unit'))}"


@lru_cache
def _env():
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)),
                             autoescape=jinja2.select_autoescape(["html"]),
                             undefined=jinja2.StrictUndefined, trim_blocks=True,
                             lstrip_blocks=True)
    env.filters.update(fmt=C.fmt, js=_js, limit=_limit)
    return env


def render_html(report: Mapping[str, Any], figures: Sequence[Figure]) -> str:
    """Self-contained HTML (inline CSS and SVG) of a validated report dict."""
    css = (TEMPLATES / "report.css").read_text()
    from service.kinds.registry import find_kind

    figs = [{"info": info, "svg": svg} for info, svg in figures]
    kind = find_kind(report.get("kind")) if report.get("report_type") == "job" else None
    return _env().get_template("report.html").render(
        r=report, figures=figs, css=css,
        creates_version=kind is not None and kind.creates_version)


STATE_OPEN, STATE_CLOSE = "<!--lvmcal:state-->", "<!--/lvmcal:state-->"


def render_state_html(state: Mapping[str, Any]) -> str:
    """The 'Record state' section of a version report (between its markers)."""
    from schemas.reports import VersionState

    s = VersionState.model_validate(dict(state)).model_dump(mode="json")
    return STATE_OPEN + _env().get_template("state.html").render(s=s) + STATE_CLOSE


def splice_state(html: str, state: Mapping[str, Any]) -> str | None:
    """``html`` (a stored version report) with its 'Record state' section replaced by
    ``state``; None if the document has no such section (rendered before it existed)."""
    start, end = html.find(STATE_OPEN), html.find(STATE_CLOSE)
    if start < 0 or end < start:
        return None
    return html[:start] + render_state_html(state) + html[end + len(STATE_CLOSE):]


# --------------------------------------------------------------------------- provenance
def read_audit_head(db: Any = None) -> dict[str, Any]:
    """The audit chain head (seq, hash) read now, read-only; or why it is unavailable.

    ``db``: the caller's session, if it has one. A request must pass its own: on SQLite
    every transaction begins IMMEDIATE, so a second transaction of the same process would
    wait for the request's lock until the busy timeout (30 s)."""
    try:

        from service.audit.checkpoint import report_head
        from service.db.engine import unit_of_work

        def read(s) -> dict[str, Any]:  # the head and its signed checkpoint
            return report_head(s)

        if db is not None:
            return read(db)
        with unit_of_work() as own:
            return read(own)
    except Exception as exc:  # reports must not fail on a DB hiccup; they say so
        return {"available": False, "reason": f"{exc.__class__.__name__}: {exc}"[:300]}


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _dump(x: Any) -> Any:
    if hasattr(x, "model_dump"):
        return x.model_dump(mode="json")
    return x


def provenance(*, network: Mapping[str, Any] | None = None,
               session: Mapping[str, Any] | None = None, job_id: str | None = None,
               calibration: Mapping[str, Any] | None = None, audit: Mapping[str, Any] | None,
               upload: Any = None) -> dict[str, Any]:
    cal = None
    if calibration:
        cal = {k: calibration.get(k) for k in ("id", "number", "status", "content_sha256")}
    return {"network": {k: (network or {}).get(k) for k in ("id", "name", "kind")}
            if network else None,
            "session": {k: (session or {}).get(k) for k in SESSION_KEYS} if session else None,
            "job_id": job_id,
            "software": {"name": "lvmcal", "version": metrology.__version__},
            "calibration_version": cal,
            "audit": {"available": False, "reason": None, "seq": None, "hash": None,
                      **dict(audit)} if audit else None,
            "instruments": [_dump(i) for i in getattr(upload, "instruments", None) or []],
            "reference_artefacts": [_dump(a) for a in
                                    getattr(upload, "reference_artefacts", None) or []],
            "generated_at": _now()}


# --------------------------------------------------------------------------- assemble
def finish(report: dict[str, Any], figures: list[Figure], notes: list[str], *,
           pdf: bool | None = None, t0: float) -> tuple[dict[str, Any], list[tuple[str, str,
                                                                                   bytes]]]:
    """Attach figures, validate, render HTML (+ PDF); returns (report, artifacts)."""
    from service.reports.pdf import html_to_pdf, pdf_enabled

    have = {f[0]["id"] for f in figures}
    for c in report["checks"]:
        c["plots"] = [p for p in c["plots"] if p in have]
    report["figures"] = [f[0] for f in figures]
    report["notes"] = list(report.get("notes") or []) + notes
    t_fig = time.perf_counter()
    report = Report.model_validate(report).model_dump(mode="json")
    html = render_html(report, figures)
    t_html = time.perf_counter()
    artifacts = [("report.html", HTML_TYPE, html.encode())]
    want_pdf = pdf_enabled() if pdf is None else pdf
    rendering: dict[str, Any] = {"html": True, "pdf": False,
                                 "figures_s": round(t_fig - t0, 3),
                                 "html_s": round(t_html - t_fig, 3)}
    if want_pdf:
        try:
            artifacts.append(("report.pdf", PDF_TYPE, html_to_pdf(html)))
            rendering["pdf"] = True
        except Exception as exc:
            log.exception("PDF rendering failed")
            rendering["pdf_error"] = f"{exc.__class__.__name__}: {exc}"[:300]
        rendering["pdf_s"] = round(time.perf_counter() - t_html, 3)
    else:
        rendering["pdf_skipped"] = "disabled by settings (LVMCAL_REPORTS_PDF=0)"
    rendering["total_s"] = round(time.perf_counter() - t0, 3)
    report["rendering"] = rendering
    return report, artifacts


def build_context(ctx: Any) -> dict[str, Any]:
    """Plain inputs the checks / plots need from a JobContext (calibration used, upload)."""
    out: dict[str, Any] = {}
    cal = getattr(ctx, "calibration", None)
    if cal:
        out["calibration"] = cal
        params = cal.get("parameters") or {}
        if "stations" in params:
            out["stations"] = params["stations"]
            out["station_ids"] = params.get("station_ids")
        if "transmitters" in params:
            out["transmitters"] = params["transmitters"]
    data = getattr(getattr(ctx, "upload", None), "data", None)
    if data is not None and hasattr(data, "pdop_threshold"):
        out["pdop_threshold"] = data.pdop_threshold
    return out


def build_job_qa(ctx: Any, result: Mapping[str, Any], *,
                 audit: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON QA report of a finished job (checks, verdict, tables, provenance; no
    figures): what the job stores when it succeeds. Cheap (milliseconds): the documents
    are rendered from it later (:func:`render_job_documents`), so the verdict of every
    rendering is this one.

    ``ctx`` is a :class:`service.usecases.compute.JobContext`, ``result`` the engine result
    as stored; ``audit`` overrides the audit head (default: read from the database now).
    """
    context = build_context(ctx)
    network = getattr(ctx, "network", None) or {}
    report = C.build_job_report(ctx.kind, result, network.get("tolerances"), context)
    report["provenance"] = provenance(network=network, session=getattr(ctx, "session", None),
                                      job_id=getattr(ctx, "job_id", None),
                                      calibration=getattr(ctx, "calibration", None),
                                      audit=audit if audit is not None else read_audit_head(),
                                      upload=getattr(ctx, "upload", None))
    report["rendering"] = {"status": "pending"}
    return Report.model_validate(report).model_dump(mode="json")


def render_job_documents(ctx: Any, result: Mapping[str, Any], report: Mapping[str, Any], *,
                         pdf: bool | None = None
                         ) -> tuple[dict[str, Any], list[tuple[str, str, bytes]]]:
    """Figures, HTML and (unless disabled) PDF of a job from its stored JSON QA report
    (:func:`build_job_qa`): the checks and the verdict are taken as they are, only the
    figures are added. Returns (the report with its figures, [(name, media type, bytes)]):
    ``report.json``, ``report.html`` and ``report.pdf``."""
    t0 = time.perf_counter()
    rep = copy.deepcopy(dict(report))
    rep.pop("rendering", None)
    figures, notes = job_figures(ctx.kind, result, rep, build_context(ctx))
    rep, artifacts = finish(rep, figures, notes, pdf=pdf, t0=t0)
    rep["rendering"]["status"] = "ready"
    artifacts.insert(0, ("report.json", JSON_TYPE,
                         json.dumps(rep, ensure_ascii=False).encode()))
    return rep, artifacts


def render_job_report(ctx: Any, outcome: Any, *, audit: Mapping[str, Any] | None = None,
                      pdf: bool | None = None
                      ) -> tuple[dict[str, Any], list[tuple[str, str, bytes]]]:
    """QA report of a finished job in one step (:func:`build_job_qa` then
    :func:`render_job_documents`): (report JSON dict, [(name, media type, bytes)]).
    ``outcome`` is an ``Outcome`` (its ``result`` dict is the engine result as stored);
    ``pdf`` overrides ``settings.reports_pdf``. Used by examples and tests; the service
    stores the JSON at once and renders the documents as a separate work item."""
    qa = build_job_qa(ctx, outcome.result, audit=audit)
    report, artifacts = render_job_documents(ctx, outcome.result, qa, pdf=pdf)
    return report, [a for a in artifacts if a[0] != "report.json"]


def render_version_report(version: Mapping[str, Any],
                          history: Sequence[Mapping[str, Any]] | None = None, *,
                          network: Mapping[str, Any] | None = None,
                          tolerances: Mapping[str, Any] | None = None,
                          audit: Mapping[str, Any] | None = None, pdf: bool | None = None
                          ) -> tuple[dict[str, Any], list[tuple[str, str, bytes]]]:
    """QA report of a calibration version, for the worker to store with the version.

    ``version``: the version's fields (id, network_id, number, status, kind, parameters,
    parameter_names, datum, variance_factor, dof, residual_stats, inputs, solver,
    content_sha256, job_id, created_at) plus ``covariance`` (ndarray or nested list, mm² /
    rad²). ``history``: earlier (and this) versions of the network, each a version dict like
    this one or ``{number, station_ids, stations (n,3) mm, sigmas (n,3) mm}``; drives the
    drift timeline. Tolerances default to ``network["tolerances"]``.

    Returns (report, artifacts) with artifacts ``report.json``, ``report.html`` and (unless
    disabled) ``report.pdf`` — store them with ``calibration_version_id``.
    """
    t0 = time.perf_counter()
    tol_in = tolerances if tolerances is not None else (network or {}).get("tolerances")
    report = C.build_version_report(version, history, tol_in)
    inputs = version.get("inputs") or []
    session = None
    if inputs:
        first = inputs[0]
        session = {"id": first.get("session_id") or first.get("id"),
                   "sha256": first.get("sha256")}
        if len(inputs) > 1:
            session["id"] = ", ".join(str(i.get("session_id")) for i in inputs)
            session["sha256"] = ", ".join(str(i.get("sha256")) for i in inputs)
    report["provenance"] = provenance(
        network=network or {"id": version.get("network_id")}, session=session,
        job_id=version.get("job_id"),
        # the version's status is in report["lifecycle"], which is kept current
        calibration={k: v for k, v in version.items() if k != "status"},
        audit=audit if audit is not None else read_audit_head())
    sw = (version.get("solver") or {})
    if sw.get("version"):
        report["provenance"]["software"] = {"name": str(sw.get("software", "lvmcal")),
                                            "version": str(sw["version"])}
    figs, notes = version_figures(version, history, report)
    report, artifacts = finish(report, figs, notes, pdf=pdf, t0=t0)
    artifacts.insert(0, ("report.json", JSON_TYPE,
                         json.dumps(report, ensure_ascii=False, indent=1).encode()))
    return report, artifacts


def render_failed_job_report(job: Mapping[str, Any], *, network: Mapping[str, Any] | None = None,
                             session: Mapping[str, Any] | None = None,
                             audit: Mapping[str, Any] | None = None,
                             html: bool = True, pdf: bool = False
                             ) -> tuple[dict[str, Any], list[tuple[str, str, bytes]]]:
    """QA report of a failed job, built from the job row (``id, kind, error, attempts``):
    verdict FAIL with the failure's reason and message. Cheap (no figures); the PDF only
    when asked. Returns (report, artifacts) like :func:`render_job_report`."""
    from service.reports.checks.jobs import build_failed_job_report
    from service.reports.pdf import html_to_pdf

    t0 = time.perf_counter()
    net = dict(network or {})
    report = build_failed_job_report(job.get("kind") or "unknown", job.get("error"),
                                     net.get("tolerances"), attempts=job.get("attempts"))
    report["provenance"] = provenance(network=net or None, session=session,
                                      job_id=job.get("id"),
                                      calibration=job.get("calibration"),
                                      audit=audit if audit is not None else read_audit_head())
    report = Report.model_validate(report).model_dump(mode="json")
    artifacts: list[tuple[str, str, bytes]] = []
    rendering: dict[str, Any] = {"html": False, "pdf": False}
    if html or pdf:
        page = render_html(report, [])
        rendering["html"] = True
        artifacts.append(("report.html", HTML_TYPE, page.encode()))
        if pdf:
            artifacts.append(("report.pdf", PDF_TYPE, html_to_pdf(page)))
            rendering["pdf"] = True
    rendering["total_s"] = round(time.perf_counter() - t0, 3)
    report["rendering"] = rendering
    return report, artifacts
