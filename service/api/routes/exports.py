"""Results out in other formats than JSON: CSV of a job's measured points and of a
calibration version's stations, and the points as a QIF 3.0 results document
(``docs/qif.md``).

Every document is built from stored, immutable rows (a succeeded job's result, a version's
content), so its bytes do not change: the ETag is their SHA-256 and If-None-Match answers
304. A job that has not succeeded answers 409 like ``GET /v1/jobs/{id}/result``; a kind
without points (a plan) 404.
"""

from __future__ import annotations

import hashlib

from fastapi import APIRouter, Depends, Header, Response
from sqlalchemy import select
from sqlalchemy.orm import Session, undefer

import metrology
from service.api.deps import db_session
from service.api.routes.versions import VersionNumber
from service.api.scoping import job_in_site, network_in_site
from service.db.models import Job, JobResult, MeasurementSession, Network
from service.kinds.registry import family_of
from service.registry import qif, tables
from service.registry import versions as registry
from service.security import Actor, requires
from service.usecases.errors import Conflict, NotFound
from service.usecases.scope import visible_job, visible_network

router = APIRouter(tags=["exports"])

CSV = "text/csv; charset=utf-8"
QIF = "application/xml"
_CONDITIONAL = {304: {"description": "Not modified (If-None-Match matches the ETag)"}}
_JOB_ERRORS = {404: {"description": "No such job, or its kind has no points (no_points)"},
               409: {"description": "The job has not succeeded (not_finished)"},
               **_CONDITIONAL}


def _etag_matches(if_none_match: str | None, etag: str) -> bool:
    if not if_none_match:
        return False
    tags = {t.strip().removeprefix("W/") for t in if_none_match.split(",")}
    return "*" in tags or f'"{etag}"' in tags


def _send(content: bytes, media_type: str, filename: str,
          if_none_match: str | None) -> Response:
    """The document with its SHA-256 as ETag, or 304 when the client has it."""
    etag = hashlib.sha256(content).hexdigest()
    headers = {"ETag": f'"{etag}"', "Cache-Control": "private, max-age=0"}
    if _etag_matches(if_none_match, etag):
        return Response(status_code=304, headers=headers)
    headers["Content-Disposition"] = f'attachment; filename="{filename}"'
    return Response(content, media_type=media_type, headers=headers)


class NotFinished(Conflict):
    """409 as ``GET /v1/jobs/{id}/result`` answers it: the job has no result (yet)."""

    title, reason = "Job has no result", "not_finished"

    def __init__(self, job: Job):
        super().__init__(f"job is {job.status}")
        self.headers = {"Retry-After": "1"} if job.status in ("queued", "running") else {}


class NoPointsProblem(NotFound):
    title, reason = "No points", "no_points"


def _points(job_id: str, db: Session, actor: Actor
            ) -> tuple[Job, JobResult, tables.PointSet]:
    """The succeeded job, its result and its points (409 / 404 problems otherwise)."""
    job = visible_job(db, job_id, actor.site)
    if job.status != "succeeded":
        raise NotFinished(job)
    res = db.execute(select(JobResult).options(undefer(JobResult.payload))
                     .where(JobResult.job_id == job_id)).scalar_one()
    try:
        return job, res, tables.measured_points(job.kind, res.payload or {})
    except tables.NoPoints as exc:
        raise NoPointsProblem(str(exc)) from None


@router.get("/jobs/{job_id}/points.csv", responses=_JOB_ERRORS,
            response_class=Response, dependencies=[Depends(job_in_site)],
            summary="A succeeded job's points as CSV (x, y, z, standard and expanded "
                    "uncertainties, 95 % radius, status; mm)")
def get_job_points_csv(job_id: str,
                       if_none_match: str | None = Header(None),
                       db: Session = Depends(db_session),
                       actor: Actor = Depends(requires("read"))) -> Response:
    """Measured points (``multilateration.measure``), positioned receivers
    (``wmps.measure``), self-calibration targets (``multilateration.selfcal``) or the
    receivers of a wMPS orientation (``wmps.orientation``): one row each, in the session's
    order, with the values of the JSON result. Columns: see
    :func:`service.registry.tables.points_csv`."""
    job, _res, points = _points(job_id, db, actor)
    return _send(tables.points_csv(points), CSV, f"lvmcal-job-{job.id}-points.csv",
                 if_none_match)


@router.get("/jobs/{job_id}/points.qif", responses=_JOB_ERRORS,
            response_class=Response, dependencies=[Depends(job_in_site)],
            summary="A succeeded job's points as a QIF 3.0 results document (XML)")
def get_job_points_qif(job_id: str,
                       if_none_match: str | None = Header(None),
                       db: Session = Depends(db_session),
                       actor: Actor = Depends(requires("read"))) -> Response:
    """The points of ``points.csv`` as QIF 3.0 ``PointFeatureMeasurement`` elements (the
    mapping and what is not written: docs/qif.md)."""
    job, res, points = _points(job_id, db, actor)
    sess = db.get(MeasurementSession, job.session_id)
    net = db.get(Network, job.network_id)
    doc = qif.points_qif(
        points,
        job={"id": job.id, "kind": job.kind, "finished_at": job.finished_at,
             "qa_verdict": (res.summary or {}).get("qa_verdict")},
        session=None if sess is None else {"id": sess.id, "sha256": sess.sha256,
                                           "operator": sess.operator,
                                           "measured_at": sess.measured_at},
        network=None if net is None else {"id": net.id, "name": net.name},
        software_version=metrology.__version__)
    return _send(doc, QIF, f"lvmcal-job-{job.id}-points.qif", if_none_match)


@router.get("/networks/{network_id}/versions/{number}/stations.csv",
            responses={404: {"description": "No such network or version"}, **_CONDITIONAL},
            response_class=Response, dependencies=[Depends(network_in_site)],
            summary="A calibration version's stations / transmitters with their "
                    "uncertainties as CSV (ETag = SHA-256 of the bytes)")
def get_version_stations_csv(network_id: str, number: VersionNumber,
                             if_none_match: str | None = Header(None),
                             db: Session = Depends(db_session),
                             actor: Actor = Depends(requires("read"))) -> Response:
    """Multilateration: one row per station and one for the home point (coordinates, their
    standard and 95 % expanded uncertainties, the station's 95 % region, dead path, the
    coordinates the datum fixes). wMPS: one row per transmitter (head centre and pose with
    their uncertainties). mm and rad, as stored; columns: see
    :func:`service.registry.tables.stations_csv`."""
    visible_network(db, network_id, actor.site)
    v = registry.get_version(db, network_id, number, covariance=True)
    content = tables.stations_csv(family_of(v.kind) or "multilateration", v.parameters,
                                  v.parameter_names, registry.load_covariance(v),
                                  v.variance_factor, v.dof)
    return _send(content, CSV, f"{network_id}-v{number}-stations.csv", if_none_match)
