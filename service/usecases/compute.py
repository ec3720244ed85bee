"""From a claimed job to its outcome, without writes: load the job's context (the parsed
verbatim upload, network, session, calibration version used), run the kind's runner
(:data:`service.kinds.registry.KINDS`), build the JSON QA report (the verdict).

:mod:`service.usecases.jobs` stores the outcome in the caller's transaction; the HTML / PDF
documents come later (:mod:`service.usecases.reports`).
"""

from __future__ import annotations

import logging

from sqlalchemy import select
from sqlalchemy.orm import undefer

from service.db.engine import unit_of_work
from service.db.models import CalibrationVersion, Job, MeasurementSession, Network
from service.kinds.base import JobContext, Outcome
from service.kinds.registry import get_kind
from service.registry.versions import load_covariance
from service.usecases.sessions import parse_upload

__all__ = ["JobContext", "Outcome", "compute_job", "load_context"]

log = logging.getLogger(__name__)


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
    outcome = get_kind(ctx.kind).run(ctx)
    from service.reports.render import build_job_qa

    outcome.report = build_job_qa(ctx, outcome.result)
    return outcome
