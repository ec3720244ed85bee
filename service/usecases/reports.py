"""Rendering a job's documents after it succeeded: a work item of its own, claimed like a job.

A job is ``succeeded`` as soon as its result, its calibration version and its JSON QA report
(the verdict) commit (:mod:`service.usecases.jobs`). Its HTML and PDF, and the report of the
version it created, are rendered afterwards by any worker, so a 15 ms solve is not a 10 s
job. The state is on the job row (migration 0005): ``report_status`` pending -> rendering ->
ready, or failed (retried with back-off while ``report_attempts < max_attempts``).

* claim: ``UPDATE jobs SET report_status='rendering', report_attempts=report_attempts+1 ...
  WHERE id=:id AND (pending, or rendering by a worker silent for stale_after_s, or failed
  and due for a retry)``: one renderer per item; a renderer killed mid-way leaves it to the
  next, so no document is ever lost;
* render outside any transaction (no lock is held while drawing); the checks and the
  verdict are the stored JSON report's, only figures are added;
* store: the documents (each name once) and ``ready`` in one transaction that first checks
  the claim is still this renderer's (same attempt); then the version's documents
  (:func:`service.registry.export.store_version_documents`, idempotent).
"""

from __future__ import annotations

import hashlib
import logging
from datetime import timedelta

from sqlalchemy import and_, or_, select, update
from sqlalchemy.orm import undefer

from service.db.engine import unit_of_work
from service.db.models import Artifact, CalibrationVersion, Job, JobResult, utcnow
from service.settings import get_settings

log = logging.getLogger(__name__)


def due_for_rendering():
    """SQL condition: succeeded jobs whose documents are due for rendering now (pending, a
    claim gone silent, or a failed attempt due for a retry); shared with the reconciler."""
    s = get_settings()
    now = utcnow()
    stale = now - timedelta(seconds=s.stale_after_s)
    return and_(Job.status == "succeeded", or_(
        Job.report_status == "pending",
        and_(Job.report_status == "rendering", Job.report_claimed_at < stale),
        # failed renderings are retried after stale_after_s (the verdict is stored anyway)
        and_(Job.report_status == "failed", Job.report_attempts < Job.max_attempts,
             Job.report_claimed_at < stale)))


def reports_to_render(limit: int = 10) -> list[str]:
    """Ids of succeeded jobs whose documents are due (oldest first)."""
    with unit_of_work() as db:
        return list(db.execute(select(Job.id).where(due_for_rendering()).order_by(Job.finished_at)
                               .limit(limit)).scalars())


def claim_report(job_id: str) -> int | None:
    """Claim the rendering of ``job_id``'s documents; the attempt number, or None."""
    with unit_of_work() as db:
        res = db.execute(update(Job).where(Job.id == job_id, due_for_rendering())
                         .values(report_status="rendering",
                                 report_attempts=Job.report_attempts + 1,
                                 report_claimed_at=utcnow())
                         .execution_options(synchronize_session=False))
        if res.rowcount != 1:
            return None
        return int(db.execute(select(Job.report_attempts).where(Job.id == job_id))
                   .scalar_one())


def _owned(job_id: str, attempt: int):
    return and_(Job.id == job_id, Job.report_status == "rendering",
                Job.report_attempts == attempt)


def render_report(job_id: str) -> str:
    """Render and store the documents of job ``job_id`` (and of the version it created).
    Returns ready, failed, skipped (not due / claimed by another) or lost (re-claimed
    meanwhile). Idempotent."""
    from service.registry.export import store_version_documents
    from service.reports.render import render_job_documents
    from service.usecases.compute import load_context

    attempt = claim_report(job_id)
    if attempt is None:
        return "skipped"
    try:
        ctx = load_context(job_id)
        with unit_of_work() as db:
            res = db.execute(select(JobResult)
                             .options(undefer(JobResult.payload), undefer(JobResult.report))
                             .where(JobResult.job_id == job_id)).scalar_one()
            payload, report = res.payload, res.report
            version_id = db.execute(select(CalibrationVersion.id).where(
                CalibrationVersion.job_id == job_id)).scalar_one_or_none()
        _rep, artifacts = render_job_documents(ctx, payload, report)
        with unit_of_work() as db:
            if db.execute(select(Job.id).where(_owned(job_id, attempt))
                          .with_for_update()).first() is None:
                return "lost"
            have = set(db.execute(select(Artifact.name).where(Artifact.job_id == job_id))
                       .scalars())
            for name, media_type, content in artifacts:
                if name not in have:
                    db.add(Artifact(job_id=job_id, name=name, media_type=media_type,
                                    content=content,
                                    sha256=hashlib.sha256(content).hexdigest()))
        if version_id is not None:
            store_version_documents(version_id)
        with unit_of_work() as db:
            db.execute(update(Job).where(_owned(job_id, attempt))
                       .values(report_status="ready", report_error=None)
                       .execution_options(synchronize_session=False))
        return "ready"
    except Exception as exc:
        log.exception("rendering the documents of job %s failed (attempt %d)", job_id, attempt)
        with unit_of_work() as db:
            db.execute(update(Job).where(_owned(job_id, attempt))
                       .values(report_status="failed", report_claimed_at=utcnow(),
                               report_error={"reason": "render_error",
                                             "message": repr(exc)[:2000]})
                       .execution_options(synchronize_session=False))
        return "failed"


def render_due_reports(limit: int = 1) -> int:
    """Render up to ``limit`` due job documents (a runner's idle work); how many got ready."""
    return sum(render_report(job_id) == "ready" for job_id in reports_to_render(limit))


def documents_not_ready(job: Job) -> bool:
    """Whether the job's documents are still to come: pending, being rendered, or failed and
    retried (a job without a rendering state has none to wait for)."""
    return job.report_status in ("pending", "rendering", "failed")


def report_state(job: Job) -> str | None:
    """The public state of a job's documents: pending (also while rendering), ready,
    failed; None while the job has not succeeded."""
    if job.status != "succeeded":
        return None
    st = job.report_status or "pending"
    return "pending" if st == "rendering" else st
