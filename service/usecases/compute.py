"""From a claimed job to its stored outcome: parse the verbatim upload, run the numerical
core, build the JSON QA report (the verdict), then (in the caller's transaction) store
everything. The HTML / PDF documents come later (:mod:`service.usecases.reports`)."""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, undefer

from service.audit import append_event
from service.db.engine import unit_of_work
from service.db.models import (
    Artifact,
    CalibrationVersion,
    Job,
    JobResult,
    MeasurementSession,
    Network,
    utcnow,
)
from service.registry.versions import (
    NewCalibration,
    create_version,
    load_covariance,
    qa_of_report,
)
from service.usecases.sessions import parse_upload

log = logging.getLogger(__name__)


@dataclass
class JobContext:
    """Everything a runner may read: the parsed upload and, for measurements, the version."""

    job_id: str
    kind: str
    upload: Any
    network: dict[str, Any]
    session: dict[str, Any]
    calibration: dict[str, Any] | None = None  # version row fields + "covariance" ndarray


@dataclass
class Outcome:
    """What a runner returns: JSON-able result, summary, optional new calibration."""

    result: dict[str, Any]
    summary: dict[str, Any]
    calibration: NewCalibration | None = None
    report: dict[str, Any] | None = None
    artifacts: list[tuple[str, str, bytes]] = field(default_factory=list)


def runners() -> dict:
    from service.usecases.runners import multilateration, wmps

    return {**multilateration.RUNNERS, **wmps.RUNNERS}


def load_context(job_id: str) -> JobContext:
    with unit_of_work() as db:
        job = db.execute(select(Job).where(Job.id == job_id)).scalar_one()
        sess = db.execute(select(MeasurementSession).options(undefer(MeasurementSession.raw))
                          .where(MeasurementSession.id == job.session_id)).scalar_one()
        net = db.get(Network, job.network_id)
        calibration = None
        if job.calibration_version_id:
            v = db.execute(select(CalibrationVersion)
                           .options(undefer(CalibrationVersion.covariance))
                           .where(CalibrationVersion.id == job.calibration_version_id)
                           ).scalar_one()
            calibration = {"id": v.id, "number": v.number, "status": v.status,
                           "parameters": v.parameters, "parameter_names": v.parameter_names,
                           "datum": v.datum, "variance_factor": v.variance_factor, "dof": v.dof,
                           "covariance": load_covariance(v), "content_sha256": v.content_sha256}
        # dispatch on the stored media type: JSON, or multipart JSON + CSV tables
        upload = parse_upload(sess.raw, sess.content_type)
        return JobContext(
            job_id=job.id, kind=job.kind, upload=upload,
            network={"id": net.id, "name": net.name, "kind": net.kind,
                     "tolerances": net.tolerances, "instruments": net.instruments},
            session={"id": sess.id, "sha256": sess.sha256, "operator": sess.operator,
                     "measured_at": sess.measured_at.isoformat() if sess.measured_at else None,
                     "uploaded_by": sess.uploaded_by},
            calibration=calibration,
        )


def compute_job(job_id: str) -> Outcome:
    """Pure computation of a job (no writes): the runner, then the JSON QA report (checks
    and verdict, milliseconds). The HTML / PDF documents are rendered after the job
    succeeded (:mod:`service.usecases.reports`). Raises MetrologyError on unsolvable data."""
    ctx = load_context(job_id)
    outcome = runners()[ctx.kind](ctx)
    from service.reports.render import build_job_qa

    outcome.report = build_job_qa(ctx, outcome.result)
    return outcome


def store_outcome(db: Session, claim, outcome: Outcome) -> str | None:
    """Write the result, its artifacts and the calibration version (with their audit events).

    The job stays ``running``: :func:`mark_succeeded` finishes it once the version's report
    is stored too. The job report's verdict goes into the summary (``qa_verdict``) and, with
    its checks and tolerances, onto the new version: one verdict per computation.
    Idempotent per job: if an earlier attempt of this job stored its outcome and then died,
    nothing is written again and that attempt's version is returned.
    Returns the id of the job's calibration version, if it has one.
    """
    job = db.get(Job, claim.job_id)
    existing = db.execute(select(CalibrationVersion.id).where(
        CalibrationVersion.job_id == job.id)).scalar_one_or_none()
    if db.execute(select(JobResult.id).where(JobResult.job_id == job.id)).first():
        return existing
    sess = db.get(MeasurementSession, job.session_id)
    version = None
    qa = qa_of_report(outcome.report)
    outcome.summary["qa_verdict"] = qa["verdict"]["status"] if qa else None
    if outcome.calibration is not None:
        version = create_version(db, network_id=job.network_id, job_id=job.id,
                                 calib=outcome.calibration,
                                 inputs=[{"session_id": sess.id, "sha256": sess.sha256}],
                                 actor=job.created_by, qa=qa)
        outcome.summary["calibration_version"] = {"id": version.id, "number": version.number,
                                                  "qa_verdict": version.qa_verdict}
        if outcome.report is not None:  # the JSON job report names the version it created
            outcome.report.setdefault("provenance", {})["created_version"] = {
                "id": version.id, "number": version.number}
    db.add(JobResult(job_id=job.id, summary=outcome.summary, payload=outcome.result,
                     report=outcome.report))
    for name, media_type, content in outcome.artifacts:
        db.add(Artifact(job_id=job.id, name=name, media_type=media_type, content=content,
                        sha256=hashlib.sha256(content).hexdigest()))
    return version.id if version is not None else None


def mark_succeeded(db: Session, claim) -> None:
    """Finish a job whose outcome is stored: status, timings and the job.succeeded event;
    its documents become a pending rendering (``report_status``)."""
    job = db.get(Job, claim.job_id)
    summary = db.execute(select(JobResult.summary).where(JobResult.job_id == job.id)
                         ).scalar_one()
    now = utcnow()
    job.status, job.finished_at, job.error = "succeeded", now, None
    job.report_status, job.report_attempts, job.report_claimed_at = "pending", 0, None
    job.duration_s = (now - job.started_at).total_seconds()
    append_event(db, actor=f"worker:{claim.worker}", action="job.succeeded", subject_type="job",
                 subject_id=job.id, network_id=job.network_id,
                 details={"attempt": claim.attempt, "summary": _small(summary)})


def _small(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if isinstance(v, int | float | str | bool | None)}
