"""QA report downloads of jobs and calibration versions.

The JSON report (checks and verdict) is stored when the job succeeds; HTML and PDF (and the
version's report) are rendered right after by a worker (``report: pending | ready |
failed`` on the job and the version; 409 ``report_pending`` with Retry-After until then).
``.../report`` negotiates on ``Accept``
(application/json, text/html, application/pdf; JSON when anything goes);
``.../report.json|.html|.pdf`` name the format explicitly. A missing report is a 404 problem,
a job that has not finished a 409 problem.

* A version report always shows the record's current state (status, approval, activation,
  overrides): a stored document rendered for an earlier state gets the current 'Record
  state' put in on the fly (JSON, HTML: cheap), and a stale PDF is rendered again from that
  HTML once and stored (the worker usually did so already, right after the transition).
* A failed job's report is built from the job's error when asked (verdict FAIL, the reason
  and message in a ``computation`` check; no figures).
"""

from __future__ import annotations

import hashlib
import json
from typing import Literal

from fastapi import APIRouter, Depends, Request, Response
from sqlalchemy import select
from sqlalchemy.orm import Session, undefer

from schemas.reports import Report
from service.api.deps import db_session
from service.api.problems import TYPE_BASE, problem
from service.api.routes.versions import VersionNumber
from service.api.scoping import job_in_site, network_in_site
from service.db.models import Artifact, CalibrationVersion, Job, JobResult, MeasurementSession
from service.db.models import Network as NetworkRow
from service.registry import export
from service.settings import get_settings
from service.usecases import jobs as jobs_uc
from service.usecases.reports import documents_not_ready

router = APIRouter(tags=["reports"])

Fmt = Literal["json", "html", "pdf"]
MEDIA = {"json": "application/json", "html": "text/html; charset=utf-8",
         "pdf": "application/pdf"}
_BY_TYPE = {"application/json": "json", "text/html": "html", "application/pdf": "pdf"}
_RESPONSES = {
    200: {"description": "The report", "model": Report, "content": {
        "text/html": {"schema": {"type": "string"}},
        "application/pdf": {"schema": {"type": "string", "format": "binary"}}}},
    404: {"description": "No such job / version, or its report was not rendered"},
    406: {"description": "None of the accepted media types is available"},
    409: {"description": "The job has not finished (yet), or the HTML / PDF is still being "
                         "rendered (report_pending, with Retry-After; the JSON report with "
                         "the verdict is available as soon as the job succeeded)"},
    503: {"description": "The version's PDF could not be rendered with its current state "
                         "(the JSON and HTML reports are current)"},
}


def negotiate(accept: str | None) -> Fmt | None:
    """Pick json / html / pdf from an Accept header (q-values honoured; ties keep the order
    json, html, pdf). None if nothing acceptable."""
    if not accept or not accept.strip():
        return "json"
    best: tuple[tuple[float, int, int, int], Fmt] | None = None
    refused = {_BY_TYPE[p.split(";")[0].strip().lower()] for p in accept.split(",")
               if p.split(";")[0].strip().lower() in _BY_TYPE
               and any(f.strip() in ("q=0", "q=0.0", "q=0.00", "q=0.000")
                       for f in p.split(";")[1:])}
    for order, part in enumerate(accept.split(",")):
        fields = [f.strip() for f in part.split(";")]
        mtype = fields[0].lower()
        q = 1.0
        for f in fields[1:]:
            if f.startswith("q="):
                try:
                    q = float(f[2:])
                except ValueError:
                    q = 0.0
        if q <= 0:
            continue
        if mtype in ("*/*", "application/*"):
            cands: list[Fmt] = ["json", "html", "pdf"] if mtype == "*/*" else ["json", "pdf"]
        elif mtype == "text/*":
            cands = ["html"]
        elif mtype in _BY_TYPE:
            cands = [_BY_TYPE[mtype]]  # type: ignore[list-item]
        else:
            continue
        specific = 0 if "*" in mtype else 1
        for rank, c in enumerate(cands):
            if c in refused:
                continue
            key = (q, specific, -order, -rank)
            if best is None or key > best[0]:
                best = (key, c)
    return best[1] if best else None


def _not_found(request: Request, detail: str) -> Response:
    return problem(404, "Report not found", detail=detail, instance=request.url.path,
                   type_=TYPE_BASE + "report_not_found")


def _not_ready(request: Request, job: Job, what: str) -> Response:
    """409 with Retry-After: the document is being rendered (or its rendering failed and
    will be retried); the JSON report with the verdict is available already."""
    if job.report_status == "failed":
        err = job.report_error or {}
        return problem(409, "Report rendering failed", detail=f"{what} could not be rendered "
                       f"yet ({err.get('message') or 'error'}); it is retried",
                       instance=request.url.path, type_=TYPE_BASE + "report_failed",
                       headers={"Retry-After": str(int(get_settings().stale_after_s) + 1)})
    return problem(409, "Report not ready", detail=f"{what} is being rendered; the JSON "
                   "report with the verdict is available now", instance=request.url.path,
                   type_=TYPE_BASE + "report_pending", headers={"Retry-After": "1"})


def _send(fmt: Fmt, content: bytes, stem: str, *, etag: str | None = None) -> Response:
    disposition = "attachment" if fmt == "pdf" else "inline"
    headers = {"Content-Disposition": f'{disposition}; filename="{stem}.{fmt}"',
               "Vary": "Accept", "Cache-Control": "private, max-age=0"}
    if etag:
        headers["ETag"] = f'"{etag}"'
    return Response(content, media_type=MEDIA[fmt], headers=headers)


def _artifact(db: Session, name: str, *, job_id: str | None = None,
              version_id: str | None = None) -> Artifact | None:
    stmt = select(Artifact).options(undefer(Artifact.content)).where(Artifact.name == name)
    stmt = stmt.where(Artifact.job_id == job_id) if job_id else stmt.where(
        Artifact.calibration_version_id == version_id)
    return db.execute(stmt).scalar_one_or_none()


def job_report_response(job_id: str, fmt: Fmt | None, request: Request,
                        db: Session) -> Response:
    """A job's report in ``fmt`` (or the problem saying why not); also used by the console."""
    job = jobs_uc.get_job(db, job_id)
    if fmt is None:
        return problem(406, "Not acceptable", detail="reports are available as "
                       "application/json, text/html and application/pdf",
                       instance=request.url.path, type_=TYPE_BASE + "not_acceptable")
    stem = f"lvmcal-job-{job.id}-report"
    if job.status == "failed":
        return _failed_job_report(job, fmt, stem, db)
    if job.status != "succeeded":
        return problem(409, "Job has no report", detail=f"job is {job.status}",
                       instance=request.url.path, type_=TYPE_BASE + "not_finished")
    art = _artifact(db, f"report.{fmt}", job_id=job_id)
    if fmt == "json" and art is None:  # the verdict, stored with the result; no figures yet
        res = db.execute(select(JobResult).options(undefer(JobResult.report))
                         .where(JobResult.job_id == job_id)).scalar_one_or_none()
        if res is None or res.report is None:
            return _not_found(request, f"job {job_id} has no QA report")
        body = json.dumps(res.report, ensure_ascii=False).encode()
        return _send("json", body, stem)
    if art is None and documents_not_ready(job):
        return _not_ready(request, job, f"the {fmt.upper()} report of job {job_id}")
    if art is None:
        why = " (PDF rendering is disabled or failed; see the JSON report's 'rendering')" \
            if fmt == "pdf" else ""
        return _not_found(request, f"job {job_id} has no {fmt.upper()} report{why}")
    return _send(fmt, art.content, stem, etag=art.sha256)


def _failed_job_report(job: Job, fmt: Fmt, stem: str, db: Session) -> Response:
    """The report of a failed job, built now from the job row (small, no figures)."""
    from service.reports.render import read_audit_head, render_failed_job_report

    net = db.get(NetworkRow, job.network_id)
    sess = db.get(MeasurementSession, job.session_id)
    network = {"id": net.id, "name": net.name, "kind": net.kind,
               "tolerances": net.tolerances} if net else {"id": job.network_id}
    session = {"id": sess.id, "sha256": sess.sha256, "operator": sess.operator,
               "measured_at": sess.measured_at.isoformat() if sess.measured_at else None,
               "uploaded_by": sess.uploaded_by} if sess else None
    calibration = None
    if job.calibration_version_id:
        v = db.get(CalibrationVersion, job.calibration_version_id)
        calibration = {"id": v.id, "number": v.number, "status": v.status,
                       "content_sha256": v.content_sha256} if v else None
    report, arts = render_failed_job_report(
        {"id": job.id, "kind": job.kind, "error": job.error, "attempts": job.attempts,
         "calibration": calibration}, network=network, session=session,
        audit=read_audit_head(db), html=fmt != "json", pdf=fmt == "pdf")
    if fmt == "json":
        return _send("json", json.dumps(report, ensure_ascii=False).encode(), stem)
    content = dict((name, body) for name, _t, body in arts)[f"report.{fmt}"]
    return _send(fmt, content, stem)


def version_report_response(network_id: str, number: int, fmt: Fmt | None,
                            request: Request, db: Session) -> Response:
    """A version's report in ``fmt`` with its current state (or the problem saying why
    not); the console shows exactly these bytes."""
    v = db.execute(select(CalibrationVersion).where(CalibrationVersion.network_id == network_id,
                                                    CalibrationVersion.number == number)
                   ).scalar_one_or_none()
    if v is None:
        return problem(404, "Not found", detail=f"network {network_id!r} has no calibration "
                       f"version {number}", instance=request.url.path,
                       type_=TYPE_BASE + "not_found")
    if fmt is None:
        return problem(406, "Not acceptable", detail="reports are available as "
                       "application/json, text/html and application/pdf",
                       instance=request.url.path, type_=TYPE_BASE + "not_acceptable")
    stem = f"lvmcal-{network_id}-v{number}-report"
    art = _artifact(db, f"report.{fmt}", version_id=v.id)
    if art is None and v.job_id:
        job = db.get(Job, v.job_id)
        if job is not None and documents_not_ready(job):
            return _not_ready(request, job, f"the {fmt.upper()} report of version {number}")
    if art is None:
        return _not_found(request, f"calibration version {number} of {network_id!r} has no "
                          f"{fmt.upper()} report (none was rendered for it: PDF rendering "
                          "disabled, or a version registered without a job)")
    if not export.is_stale(v, art):
        return _send(fmt, art.content, stem, etag=art.sha256)
    content = export.current_document(v, art)  # JSON / HTML: the current state put in
    if content is None:  # PDF (or an old HTML): render it again with the current state
        export.refresh_version_documents(v.id, db)
        db.commit()
        db.expire_all()
        v = db.get(CalibrationVersion, v.id)
        art = _artifact(db, f"report.{fmt}", version_id=v.id)
        if art is None or export.is_stale(v, art):
            return problem(503, "Report not current", detail=f"the {fmt.upper()} report of "
                           f"version {number} could not be rendered with the version's "
                           "current state; the JSON and HTML reports are current",
                           instance=request.url.path, type_=TYPE_BASE + "report_not_current",
                           headers={"Retry-After": "10"})
        return _send(fmt, art.content, stem, etag=art.sha256)
    return _send(fmt, content, stem, etag=hashlib.sha256(content).hexdigest())


@router.get("/jobs/{job_id}/report", responses=_RESPONSES, dependencies=[Depends(job_in_site)],
            summary="A finished job's QA report (Accept: JSON, HTML or PDF)")
def get_job_report(job_id: str, request: Request, db: Session = Depends(db_session)):
    return job_report_response(job_id, negotiate(request.headers.get("accept")), request, db)


@router.get("/jobs/{job_id}/report.{fmt}", responses=_RESPONSES,
            dependencies=[Depends(job_in_site)],
            summary="A finished job's QA report in the named format")
def get_job_report_as(job_id: str, fmt: Fmt, request: Request,
                      db: Session = Depends(db_session)):
    return job_report_response(job_id, fmt, request, db)


@router.get("/networks/{network_id}/versions/{number}/report", responses=_RESPONSES,
            dependencies=[Depends(network_in_site)],
            summary="A calibration version's QA report (Accept: JSON, HTML or PDF)")
def get_version_report(network_id: str, number: VersionNumber, request: Request,
                       db: Session = Depends(db_session)):
    return version_report_response(network_id, number, negotiate(request.headers.get("accept")),
                           request, db)


@router.get("/networks/{network_id}/versions/{number}/report.{fmt}", responses=_RESPONSES,
            dependencies=[Depends(network_in_site)],
            summary="A calibration version's QA report in the named format")
def get_version_report_as(network_id: str, number: VersionNumber, fmt: Fmt,
                          request: Request, db: Session = Depends(db_session)):
    return version_report_response(network_id, number, fmt, request, db)
