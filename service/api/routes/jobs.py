"""Uploads (202 + job location) and job state / result."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Literal

from fastapi import APIRouter, Depends, Header, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from sqlalchemy import func, select
from sqlalchemy.orm import Session, undefer

from schemas.csv_tables import is_multipart
from schemas.jobs import CreatedVersion, JobList, JobOut, JobResultOut, SessionAccepted
from service.api import parsing
from service.api.deps import db_session
from service.api.problems import TYPE_BASE, problem
from service.api.scoping import job_in_site, session_in_site
from service.db.engine import get_sessionmaker
from service.db.models import CalibrationVersion, Job, JobResult, MeasurementSession, Network
from service.dispatch import publish_job
from service.security import Actor, requires
from service.settings import get_settings
from service.usecases import jobs as jobs_uc
from service.usecases import sessions as sessions_uc
from service.usecases.errors import Unprocessable
from service.usecases.pagination import Cursor
from service.usecases.reports import report_state

router = APIRouter(tags=["sessions and jobs"])
_CONTENT_TYPE_MAX = MeasurementSession.content_type.type.length  # stored verbatim

def job_out(job: Job, created: CreatedVersion | None = None,
            qa_verdict: str | None = None) -> JobOut:
    links = {"self": f"/v1/jobs/{job.id}", "result": f"/v1/jobs/{job.id}/result",
             "session": f"/v1/sessions/{job.session_id}",
             "report": f"/v1/jobs/{job.id}/report"}
    if created is not None:
        links["created_version"] = created.href
    return JobOut(id=job.id, network_id=job.network_id, session_id=job.session_id, kind=job.kind,
                  status=job.status, attempts=job.attempts, created_by=job.created_by,
                  created_at=job.created_at, started_at=job.started_at,
                  finished_at=job.finished_at, duration_s=job.duration_s, error=job.error,
                  calibration_version_id=job.calibration_version_id, created_version=created,
                  qa_verdict="fail" if job.status == "failed" else qa_verdict,
                  report=report_state(job), links=links)


def jobs_out(db: Session, jobs: list[Job]) -> list[JobOut]:
    """Jobs with the version each created and its QA verdict (two batched queries)."""
    ids = [j.id for j in jobs]
    created: dict[str, CreatedVersion] = {}
    verdicts: dict[str, str | None] = {}
    if ids:
        for jid, vid, net, number, verdict in db.execute(
                select(CalibrationVersion.job_id, CalibrationVersion.id,
                       CalibrationVersion.network_id, CalibrationVersion.number,
                       CalibrationVersion.qa_verdict).where(CalibrationVersion.job_id.in_(ids))):
            created[jid] = CreatedVersion(id=vid, number=number, qa_verdict=verdict,
                                          href=f"/v1/networks/{net}/versions/{number}")
        done = [j.id for j in jobs if j.status == "succeeded"]
        if done:
            for jid, summary in db.execute(select(JobResult.job_id, JobResult.summary)
                                           .where(JobResult.job_id.in_(done))):
                verdicts[jid] = (summary or {}).get("qa_verdict")
    return [job_out(j, created.get(j.id), verdicts.get(j.id)) for j in jobs]


@router.post(
    "/sessions", status_code=status.HTTP_202_ACCEPTED, response_model=SessionAccepted,
    summary="Upload a measurement session; its job is queued",
    openapi_extra={"requestBody": {"required": True, "content": {
        # its examples, one per session kind: service.api.examples (added by openapi.py)
        "application/json": {"schema": {"$ref": "#/components/schemas/SessionUpload"}},
        "multipart/form-data": {
            "schema": {"type": "object", "required": ["session"], "properties": {
                "session": {"type": "string", "description": "The JSON envelope; table fields "
                            "sent as CSV parts are omitted."},
                **{name: {"type": "string", "format": "binary",
                          "description": f"CSV table filling data.{name}"}
                   for name in ("lengths", "absolute")},
                "angles": {"type": "string", "format": "binary",
                           "description": "CSV table filling data.receivers[].angles"}}},
            "encoding": {"session": {"contentType": "application/json"},
                         **{n: {"contentType": "text/csv"}
                            for n in ("lengths", "absolute", "angles")}}}}}},
    responses={200: {"description": "The same Idempotency-Key and bytes were accepted "
                      "before: the original session and job"},
               409: {"description": "The same bytes were uploaded before for this network "
                     "without an Idempotency-Key (duplicate_session; Location: its job); "
                     "?rerun=true computes them again"},
               422: {"description": "Invalid upload (RFC 9457 problem)"},
               413: {"description": "Body too large"},
               503: {"description": "Too many jobs waiting (queue_full; Retry-After)"}},
)
async def upload_session(request: Request, response: Response,
                         idempotency_key: str | None = Header(
                             None, min_length=1, max_length=200, pattern=r"^[\x21-\x7e]+$",
                             description="A client-chosen key: the same key with the same "
                             "bytes answers 200 with the original job (a safe retry)"),
                         rerun: bool = Query(False, description="Store and compute bytes "
                                             "uploaded before again (else 409 "
                                             "duplicate_session)"),
                         actor: Actor = Depends(requires("submit"))):
    # only the body is read on the event loop; parsing, validation, the database and the
    # broker run in the thread pool, so a large upload never stalls other requests
    raw = await request.body()
    return await run_in_threadpool(_accept_upload, raw, request.headers.get("content-type", ""),
                                   request.url.path, response, idempotency_key, actor, rerun)


def _accept_upload(raw: bytes, header: str, path: str, response: Response,
                   idempotency_key: str | None, actor: Actor, rerun: bool = False):
    """Validate and store an upload, commit, then publish its job (thread pool)."""
    header = header.strip()
    ctype = header.split(";")[0].strip().lower()
    if ctype == "application/json":
        stored_type = ctype
    elif is_multipart(header):
        if len(header) > _CONTENT_TYPE_MAX:
            return problem(422, "Invalid session", instance=path,
                           detail=f"Content-Type longer than {_CONTENT_TYPE_MAX} characters",
                           type_=TYPE_BASE + "validation",
                           errors=[{"field": "Content-Type", "reason": "too_long",
                                    "message": "use a boundary of at most 70 characters"}])
        stored_type = header  # with its boundary: the stored body is parsed again from it
    else:
        return problem(415, "Unsupported media type",
                       detail="send application/json, or multipart/form-data with a 'session' "
                       "JSON part and CSV table parts", instance=path,
                       type_=TYPE_BASE + "media_type",
                       errors=[{"field": "Content-Type", "reason": "unsupported",
                                "message": f"got {ctype or 'none'}"}])
    if (full := _queue_full()) is not None:  # back-pressure before the parsing work
        return full
    upload, errs = parsing.validate_any(raw, stored_type)  # large bodies: parser process
    if errs is not None:
        return problem(422, "Invalid session", instance=path, errors=errs,
                       detail="; ".join(f"{e['field']}: {e['message']}" for e in errs[:5]),
                       type_=TYPE_BASE + "validation")
    with contextmanager(db_session)() as db:  # the request's unit of work (commit / rollback)
        net = db.get(Network, upload.network_id)
        if net is not None and net.site_id != actor.site:  # as if it did not exist
            raise Unprocessable(f"unknown network {upload.network_id!r}", field="network_id",
                                reason="unknown_network")
        sess, job, created = sessions_uc.submit_session(db, upload, raw, stored_type,
                                                        actor.name, idempotency_key,
                                                        rerun=rerun)
        # the answer is built before the commit: once it is stored, nothing can fail
        accepted = SessionAccepted(session_id=sess.id, sha256=sess.sha256,
                                   job=jobs_out(db, [job])[0])
        db.commit()
    if created:
        publish_job(job.id)
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    if not created:
        response.status_code = status.HTTP_200_OK
    return accepted


def _queue_full() -> Response | None:
    """503 ``queue_full`` with Retry-After while more than ``max_queued_jobs`` jobs wait
    (0 = no limit): the client retries later; nothing is stored."""
    limit = get_settings().max_queued_jobs
    if not limit:
        return None
    with get_sessionmaker()() as db:
        waiting = db.execute(select(func.count()).select_from(Job)
                             .where(Job.status == "queued")).scalar_one()
    if waiting < limit:
        return None
    return problem(503, "Queue full", detail=f"{waiting} jobs are waiting (limit {limit}); "
                   "retry after the indicated delay", type_=TYPE_BASE + "queue_full",
                   headers={"Retry-After": str(_RETRY_QUEUE_FULL_S)})


_RETRY_QUEUE_FULL_S = 15


@router.get("/sessions/{session_id}", dependencies=[Depends(session_in_site)],
            summary="A session's metadata")
def get_session(session_id: str, db: Session = Depends(db_session)) -> dict:
    s = sessions_uc.get_session_row(db, session_id)  # its site: session_in_site
    return {"id": s.id, "network_id": s.network_id, "kind": s.kind, "sha256": s.sha256,
            "size_bytes": s.size_bytes, "content_type": s.content_type,
            "measured_at": s.measured_at, "operator": s.operator,
            "uploaded_by": s.uploaded_by, "uploaded_at": s.uploaded_at,
            "links": {"raw": f"/v1/sessions/{s.id}/raw"}}


@router.get("/sessions/{session_id}/raw", dependencies=[Depends(session_in_site)],
            summary="The upload exactly as received")
def get_session_raw(session_id: str, db: Session = Depends(db_session)) -> Response:
    s = sessions_uc.get_session_row(db, session_id)  # its site: session_in_site
    return Response(s.raw, media_type=s.content_type,
                    headers={"Digest": f"sha-256={s.sha256}", "ETag": f'"{s.sha256}"'})


@router.get("/jobs", response_model=JobList, summary="List jobs, newest first (cursor pages)",
            responses={422: {"description": "Unknown status or a malformed cursor"}})
def list_jobs(network_id: str | None = Query(None, max_length=64),
              status_: Literal["queued", "running", "succeeded", "failed"] | None = Query(
                  None, alias="status"),
              kind: str | None = Query(None, max_length=64, pattern=r"^[a-z]+\.[a-z]+$"),
              limit: int = Query(50, ge=1, le=500), cursor: Cursor = None,
              db: Session = Depends(db_session),
              actor: Actor = Depends(requires("read"))) -> JobList:
    rows, nxt = jobs_uc.list_jobs(db, site=actor.site, network_id=network_id, status=status_,
                                  kind=kind, limit=limit, cursor=cursor)
    return JobList(items=jobs_out(db, rows), next_cursor=nxt)


@router.get("/jobs/{job_id}", response_model=JobOut,
            dependencies=[Depends(job_in_site)], summary="A job's state")
def get_job(job_id: str, response: Response, db: Session = Depends(db_session)) -> JobOut:
    out = jobs_out(db, [jobs_uc.get_job(db, job_id)])[0]  # its site: job_in_site
    if out.status in ("queued", "running"):  # polling stays: when to ask again
        response.headers["Retry-After"] = "1"
    return out


@router.get("/jobs/{job_id}/result", response_model=JobResultOut,
            dependencies=[Depends(job_in_site)],
            summary="A succeeded job's result (409 while it is not finished)")
def get_job_result(job_id: str, request: Request, db: Session = Depends(db_session)):
    job = jobs_uc.get_job(db, job_id)  # its site: job_in_site
    if job.status != "succeeded":
        pending = job.status in ("queued", "running")
        return problem(409, "Job has no result", detail=f"job is {job.status}",
                       instance=request.url.path, type_=TYPE_BASE + "not_finished",
                       headers={"Retry-After": "1"} if pending else None)
    res = db.execute(select(JobResult).options(undefer(JobResult.payload))
                     .where(JobResult.job_id == job_id)).scalar_one()
    body = JobResultOut(job_id=job.id, kind=job.kind, qa_verdict=res.summary.get("qa_verdict"),
                        summary=res.summary, result=res.payload,
                        calibration_version=res.summary.get("calibration_version"))
    return JSONResponse(body.model_dump(mode="json"))
