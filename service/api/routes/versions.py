"""Calibration versions: history, life cycle (approve / reject / activate / retire), diff,
drift timeline, covariance and the filed calibration record."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Header, Path, Query, Request, Response
from fastapi.encoders import jsonable_encoder
from fastapi.responses import JSONResponse
from sqlalchemy import select
from sqlalchemy.orm import Session

from schemas.versions import (
    ActivateBody,
    ApproveBody,
    ConsecutiveDriftOut,
    CovarianceInfo,
    CovarianceOut,
    DiffOut,
    DriftOut,
    ReasonBody,
    TransitionOut,
    VersionList,
    VersionOut,
    VersionStatus,
    VersionSummary,
)
from service.api.deps import db_session
from service.api.scoping import network_in_site
from service.db.models import Artifact, CalibrationVersion, Job
from service.dispatch import request_report_refresh
from service.registry import export, history, lifecycle
from service.registry import versions as registry
from service.security import Actor, requires
from service.usecases.pagination import Cursor, decode_cursor, encode_cursor
from service.usecases.reports import report_state

router = APIRouter(prefix="/networks/{network_id}", tags=["calibration versions"],
                   dependencies=[Depends(network_in_site)])

#: a version number as the database holds it (INTEGER): larger values are not versions
VersionNumber = Annotated[int, Path(ge=1, le=2**31 - 1, description="Version number")]
Alpha = Annotated[float, Query(gt=0, lt=0.5, description="Significance level (family-wise "
                                                          "with bonferroni).")]
Correction = Annotated[str, Query(pattern="^(bonferroni|none)$",
                                  description="Multiple-test correction over stations.")]
_TRANSITION_ERRORS = {403: {"description": "Missing reviewer role, or self-approval"},
                      404: {"description": "Unknown network or version"},
                      409: {"description": "Illegal transition (the current status is named), "
                            "or (approve / activate) the version's QA verdict is not pass and "
                            "the body has no override (reason verdict_not_pass)"},
                      412: {"description": "If-Match does not match the current state"},
                      422: {"description": "Invalid body, or an override of a version that "
                            "passed (reason override_not_needed)"}}


def _links(v: CalibrationVersion) -> dict[str, str]:
    base = f"/v1/networks/{v.network_id}/versions/{v.number}"
    links = {"self": base, "covariance": f"{base}/covariance", "record": f"{base}/record.json",
             "report": f"{base}/report.html", "audit": f"/v1/audit/events?subject_id={v.id}"}
    if v.job_id:
        links["job"] = f"/v1/jobs/{v.job_id}"
        links["job_report"] = f"/v1/jobs/{v.job_id}/report"
    return links


def summary_out(v: CalibrationVersion) -> VersionSummary:
    """The list / transition view of a version."""
    return VersionSummary(
        id=v.id, network_id=v.network_id, number=v.number, status=v.status, kind=v.kind,
        job_id=v.job_id, content_sha256=v.content_sha256, state_sha256=registry.state_hash(v),
        variance_factor=v.variance_factor, dof=v.dof, qa_verdict=v.qa_verdict,
        created_by=v.created_by, created_at=v.created_at, reviewed_by=v.reviewed_by,
        reviewed_at=v.reviewed_at, review_meaning=v.review_meaning,
        review_override=v.review_override, activated_by=v.activated_by,
        activated_at=v.activated_at, activation_override=v.activation_override,
        status_changed_by=v.status_changed_by,
        status_changed_at=v.status_changed_at, status_reason=v.status_reason, links=_links(v))


def report_state_of(db: Session, v: CalibrationVersion) -> str | None:
    """pending | ready | failed: the version's documents (rendered after its job); None
    for a version without a job (no documents are rendered for it)."""
    if db.execute(select(Artifact.id).where(Artifact.calibration_version_id == v.id)
                  .limit(1)).first():
        return "ready"
    job = db.get(Job, v.job_id) if v.job_id else None
    if job is None:
        return None
    return "failed" if report_state(job) == "failed" else "pending"


def version_out(v: CalibrationVersion, report: str | None = None) -> VersionOut:
    """The full view of a version, without the covariance matrix itself."""
    return VersionOut(
        **summary_out(v).model_dump(), report=report, parameters=v.parameters,
        parameter_names=v.parameter_names, datum=v.datum, residual_stats=v.residual_stats,
        inputs=v.inputs, solver=v.solver, qa=v.qa,
        covariance=CovarianceInfo(shape=v.covariance_shape, dtype=v.covariance_dtype,
                                  sha256=v.covariance_sha256))


def _etag_matches(if_none_match: str | None, etag: str) -> bool:
    if not if_none_match:
        return False
    tags = {t.strip().removeprefix("W/") for t in if_none_match.split(",")}
    return "*" in tags or f'"{etag}"' in tags


def _conditional(v: CalibrationVersion, if_none_match: str | None) -> Response | None:
    etag = registry.state_hash(v)
    if _etag_matches(if_none_match, etag):
        return Response(status_code=304, headers={"ETag": f'"{etag}"'})
    return None


def _json(body, etag: str | None = None, **headers: str) -> JSONResponse:
    if etag:
        headers["ETag"] = f'"{etag}"'
    return JSONResponse(jsonable_encoder(body, by_alias=True), headers=headers)


@router.get("/versions", response_model=VersionList,
            summary="A network's calibration versions")
def list_versions(network_id: str, status: VersionStatus | None = None,
                  kind: str | None = Query(None, max_length=64),
                  limit: int = Query(50, ge=1, le=500), cursor: Cursor = None,
                  order: Literal["asc", "desc"] = Query(
                      "asc", description="By version number; desc: newest first (pass the "
                      "same order with the cursor)."),
                  db: Session = Depends(db_session)) -> VersionList:
    rows = registry.list_versions(db, network_id, status=status, kind=kind, limit=limit,
                                  after=decode_cursor(cursor, int),
                                  newest_first=order == "desc")
    return VersionList(items=[summary_out(v) for v in rows],
                       next_cursor=encode_cursor(rows[-1].number) if len(rows) == limit
                       else None)


@router.get("/versions/active", response_model=VersionOut,
            summary="The active version (what new measurements use)",
            responses={404: {"description": "No version is active"}})
def get_active(network_id: str, if_none_match: str | None = Header(None),
               db: Session = Depends(db_session)):
    v = registry.get_active(db, network_id)
    report = report_state_of(db, v)
    # the ETag is the record's state hash: no 304 while the documents are still pending
    return (report != "pending" and _conditional(v, if_none_match)) or _json(
        version_out(v, report), registry.state_hash(v))


@router.get("/versions/diff", response_model=DiffOut,
            summary="Changes between two versions, with a drift test per station")
def diff(network_id: str, from_: int = Query(alias="from", ge=1, le=2**31 - 1),
         to: int = Query(ge=1, le=2**31 - 1),
         alpha: Alpha = 0.05, correction: Correction = "bonferroni",
         db: Session = Depends(db_session)):
    body = history.diff_versions(db, network_id, from_, to, alpha=alpha,
                                 correction=correction)
    return _json(DiffOut.model_validate(body))


@router.get("/versions/{number}", response_model=VersionOut,
            summary="One version (ETag = state hash; If-None-Match -> 304)",
            responses={304: {"description": "Not modified"}})
def get_version(network_id: str, number: VersionNumber, if_none_match: str | None = Header(None),
                db: Session = Depends(db_session)):
    v = registry.get_version(db, network_id, number)
    report = report_state_of(db, v)
    # the ETag is the record's state hash: no 304 while the documents are still pending
    return (report != "pending" and _conditional(v, if_none_match)) or _json(
        version_out(v, report), registry.state_hash(v))


@router.get("/versions/{number}/covariance", response_model=CovarianceOut,
            summary="The version's full covariance (JSON, or raw '<f8' bytes with "
                    "Accept: application/octet-stream)")
def get_covariance(network_id: str, number: VersionNumber, request: Request,
                   if_none_match: str | None = Header(None),
                   db: Session = Depends(db_session)):
    v = registry.get_version(db, network_id, number, covariance=True)
    etag = v.covariance_sha256
    if _etag_matches(if_none_match, etag):
        return Response(status_code=304, headers={"ETag": f'"{etag}"'})
    if "application/octet-stream" in request.headers.get("accept", ""):
        registry.load_covariance(v)  # verifies the stored hash
        return Response(v.covariance, media_type="application/octet-stream", headers={
            "ETag": f'"{etag}"', "X-Covariance-Shape": ",".join(map(str, v.covariance_shape)),
            "X-Covariance-Dtype": v.covariance_dtype, "Digest": f"sha-256={etag}"})
    cov = registry.load_covariance(v)
    return _json(CovarianceOut(parameter_names=v.parameter_names, shape=v.covariance_shape,
                               dtype=v.covariance_dtype, sha256=v.covariance_sha256,
                               matrix=cov.tolist()), etag)


@router.get("/versions/{number}/record.json", summary="The calibration record to file (everything, "
            "with the version's audit events and the chain head)")
def get_record(network_id: str, number: VersionNumber, if_none_match: str | None = Header(None),
               db: Session = Depends(db_session)):
    record = export.version_record(db, network_id, number)
    if _etag_matches(if_none_match, record["record_sha256"]):  # stable apart from the time
        return Response(status_code=304, headers={"ETag": f'"{record["record_sha256"]}"'})
    name = f"{network_id}-v{number}-record.json"
    return _json(record, record["record_sha256"],
                 **{"Content-Disposition": f'attachment; filename="{name}"'})


def _transition_response(db: Session, res: lifecycle.TransitionResult) -> JSONResponse:
    db.commit()  # the response must only report a committed transition
    request_report_refresh()  # the version's stored report shows its new state soon
    body = TransitionOut(version=summary_out(res.version),
                         superseded=summary_out(res.superseded) if res.superseded else None)
    return _json(body, registry.state_hash(res.version))


@router.post("/versions/{number}/approve",
             response_model=TransitionOut, responses=_TRANSITION_ERRORS,
             summary="Approve a candidate (reviewer; not its creator; a version whose QA "
                     "verdict is not pass needs an override)")
def approve(network_id: str, number: VersionNumber, body: ApproveBody,
            if_match: str | None = Header(None), db: Session = Depends(db_session),
            actor: Actor = Depends(requires("review"))):
    res = lifecycle.approve(db, network_id, number, actor, body.meaning,
                            override=body.override.reason if body.override else None,
                            if_match=if_match)
    return _transition_response(db, res)


@router.post("/versions/{number}/reject",
             response_model=TransitionOut, responses=_TRANSITION_ERRORS,
             summary="Reject a candidate or approved version (reviewer)")
def reject(network_id: str, number: VersionNumber, body: ReasonBody,
           if_match: str | None = Header(None), db: Session = Depends(db_session),
           actor: Actor = Depends(requires("review"))):
    res = lifecycle.reject(db, network_id, number, actor, body.reason, if_match=if_match)
    return _transition_response(db, res)


@router.post("/versions/{number}/activate",
             response_model=TransitionOut, responses=_TRANSITION_ERRORS,
             summary="Make an approved version the active one; the previous one is superseded "
                     "(a version whose QA verdict is not pass needs an override)")
def activate(network_id: str, number: VersionNumber, body: ActivateBody | None = None,
             if_match: str | None = Header(None), db: Session = Depends(db_session),
             actor: Actor = Depends(requires("review"))):
    override = body.override.reason if body and body.override else None
    res = lifecycle.activate(db, network_id, number, actor, body.reason if body else None,
                             override=override, if_match=if_match)
    return _transition_response(db, res)


@router.post("/versions/{number}/retire",
             response_model=TransitionOut, responses=_TRANSITION_ERRORS,
             summary="Retire a version from use (reviewer)")
def retire(network_id: str, number: VersionNumber, body: ReasonBody,
           if_match: str | None = Header(None), db: Session = Depends(db_session),
           actor: Actor = Depends(requires("review"))):
    res = lifecycle.retire(db, network_id, number, actor, body.reason, if_match=if_match)
    return _transition_response(db, res)


@router.get("/drift", response_model=DriftOut,
                  summary="Drift timeline per station: change from the first version")
def drift(network_id: str, status: list[VersionStatus] | None = Query(None),
          alpha: Alpha = 0.05, correction: Correction = "bonferroni",
          db: Session = Depends(db_session)):
    return _json(DriftOut.model_validate(history.drift_timeline(
        db, network_id, statuses=status, alpha=alpha, correction=correction)))



@router.get("/drift/consecutive", response_model=ConsecutiveDriftOut,
            summary="Drift per station between consecutive versions (rejected ones left out; "
                    "the console's history plot)")
def get_consecutive_drift(network_id: str,
                          last: int = Query(20, ge=2, le=200, description="Compare at most "
                                            "this many newest versions."),
                          alpha: Alpha = 0.05, correction: Correction = "bonferroni",
                          db: Session = Depends(db_session)):
    return _json(ConsecutiveDriftOut.model_validate(history.consecutive_drift(
        db, network_id, last=last, alpha=alpha, correction=correction)))
