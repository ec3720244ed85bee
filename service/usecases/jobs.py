"""Running a job: claim by conditional update, compute, store, commit — exactly once.

The jobs table is the queue's source of truth, whichever runner delivers the job id
(the embedded poller or a Celery task):

* claim: ``UPDATE jobs SET status='running', attempts=attempts+1 ... WHERE id=:id AND
  (status='queued' OR (status='running' AND heartbeat_at < now - stale_after))``; only the
  worker whose update hit the row runs the job. A worker killed mid-job stops its heartbeat,
  so after ``stale_after_s`` the job is claimable again.
* run: :func:`service.usecases.compute.compute_job` (the kind's runner and the JSON QA
  report, no writes) while a :class:`Heartbeat` keeps the claim alive.
* store and finish: :func:`store_outcome` (result, artifacts, calibration version) and
  :func:`mark_succeeded` commit with the audit events in one transaction that first
  re-checks ownership (same worker, same attempt, still running). A worker that lost the
  job (it was presumed dead and re-claimed) cannot store twice.
* fail: :func:`_fail` / :func:`_finish_failed` (engine errors, time limit, last attempt);
  a crash with attempts left requeues the job.

The functions follow that order, top to bottom.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timedelta

import numpy as np
from pydantic import ValidationError
from sqlalchemy import and_, or_, select, update
from sqlalchemy.orm import Session

from metrology.errors import MetrologyError
from schemas.csv_tables import TableError
from service.audit import append_event
from service.db.engine import unit_of_work
from service.db.models import (
    Job,
    JobResult,
    MeasurementSession,
    utcnow,
)
from service.registry.versions import create_version, qa_of_report
from service.settings import get_settings
from service.usecases.compute import Outcome, compute_job
from service.usecases.errors import NotFound
from service.usecases.pagination import decode_cursor, encode_cursor
from service.usecases.scope import site_network_ids

log = logging.getLogger(__name__)


class JobTimeout(BaseException):
    """Raised inside a job that exceeded its time limit.

    A BaseException, so library code with a broad ``except Exception`` cannot swallow it.
    """


@dataclass(frozen=True)
class Claim:
    job_id: str
    worker: str
    attempt: int


def _owned(claim: Claim):
    return and_(Job.id == claim.job_id, Job.status == "running", Job.worker == claim.worker,
                Job.attempts == claim.attempt)


def claimable_job_ids(db: Session, limit: int = 10) -> list[str]:
    """Queued jobs (oldest first) and running jobs whose worker went silent."""
    stale = utcnow() - timedelta(seconds=get_settings().stale_after_s)
    stmt = (select(Job.id).where(or_(Job.status == "queued",
                                     and_(Job.status == "running", Job.heartbeat_at < stale)))
            .order_by(Job.queued_at).limit(limit))
    return list(db.execute(stmt).scalars())


def claim_job(job_id: str, worker: str) -> Claim | None:
    """Take the job if it is claimable; None if another worker has it or it is finished."""
    settings = get_settings()
    with unit_of_work() as db:
        now = utcnow()
        stale = now - timedelta(seconds=settings.stale_after_s)
        res = db.execute(
            update(Job)
            .where(Job.id == job_id,
                   or_(Job.status == "queued",
                       and_(Job.status == "running", Job.heartbeat_at < stale)))
            .values(status="running", attempts=Job.attempts + 1, worker=worker,
                    started_at=now, heartbeat_at=now)
            .execution_options(synchronize_session=False)
        )
        if res.rowcount != 1:
            return None
        job = db.execute(select(Job).where(Job.id == job_id)).scalar_one()
        if job.attempts > job.max_attempts:
            _finish_failed(db, job, {"reason": "too_many_attempts", "message":
                                     f"gave up after {job.max_attempts} attempts"}, worker)
            return None
        append_event(db, actor=f"worker:{worker}", action="job.started", subject_type="job",
                     subject_id=job.id, network_id=job.network_id,
                     details={"attempt": job.attempts, "kind": job.kind})
        return Claim(job_id, worker, job.attempts)


class Heartbeat:
    """Refreshes ``heartbeat_at`` of a claimed job from a daemon thread while it runs."""

    def __init__(self, claim: Claim):
        self.claim = claim
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="heartbeat")

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        period = get_settings().heartbeat_s
        while not self._stop.wait(period):
            try:
                with unit_of_work() as db:
                    db.execute(update(Job).where(_owned(self.claim))
                               .values(heartbeat_at=utcnow())
                               .execution_options(synchronize_session=False))
            except Exception:  # a missed beat is not fatal; the next one retries
                log.warning("heartbeat failed for job %s", self.claim.job_id, exc_info=True)


def database_fault(exc: BaseException) -> bool:
    """True when ``exc`` is the database being unreachable or failing under us (connection
    lost, server stopped, pool exhausted), not the job's own error."""
    from sqlalchemy import exc as sa_exc

    return isinstance(exc, sa_exc.OperationalError | sa_exc.InterfaceError
                      | sa_exc.DisconnectionError | sa_exc.TimeoutError) or bool(
        getattr(exc, "connection_invalidated", False))


def execute_job(job_id: str, worker: str,
                timeout_errors: tuple[type[BaseException], ...] = (JobTimeout,)) -> str:
    """Claim and run one job. Returns what happened: succeeded, failed, requeued, skipped, lost.

    Idempotent: calling it for a finished or foreign job does nothing ("skipped").
    ``timeout_errors`` are the exceptions a runner's time limit raises inside the job.
    """
    claim = claim_job(job_id, worker)
    if claim is None:
        return "skipped"
    settings = get_settings()
    t0 = time.monotonic()
    try:
        with Heartbeat(claim):
            outcome = compute_job(job_id)
            if settings.failpoint_sleep_before_store_s:
                time.sleep(settings.failpoint_sleep_before_store_s)
            if time.monotonic() - t0 > settings.job_time_limit_s:
                # backstop: a time-limit signal swallowed by library code still fails the job
                raise JobTimeout("time limit exceeded")
            # result + version + JSON QA report + succeeded in one transaction; the
            # documents (HTML, PDF, the version's report) are a pending work item of their
            # own (service.usecases.reports), never on the job's critical path
            with unit_of_work() as db:
                if not _still_owned(db, claim):
                    return "lost"
                store_outcome(db, claim, outcome)
                mark_succeeded(db, claim)
        return "succeeded"
    except MetrologyError as exc:
        err = {"reason": exc.reason, "message": exc.message, "field": exc.field}
        return _fail(claim, err)
    except np.linalg.LinAlgError as exc:  # the data, not the worker: retrying cannot help
        return _fail(claim, {"reason": "numerically_singular", "message": "the adjustment "
                             f"could not be computed ({exc}); check the sigmas and the units "
                             "of the readings"})
    except (ValidationError, TableError) as exc:  # stored under older, looser limits
        return _fail(claim, {"reason": "stored_session_invalid", "message": "the stored "
                             f"session no longer validates: {str(exc)[:500]}"})
    except timeout_errors:
        return _fail(claim, {"reason": "time_limit",
                             "message": f"job exceeded its {settings.job_time_limit_s:g} s limit"})
    except Exception as exc:
        infrastructure = database_fault(exc)
        log.exception("job %s crashed (attempt %d%s)", job_id, claim.attempt,
                      ", database fault" if infrastructure else "")
        # (if the database is still down this raises too: the task is retried, and the job,
        # silent, is reclaimed once it is back)
        with unit_of_work() as db:
            if not _still_owned(db, claim):
                return "lost"
            job = db.get(Job, job_id)
            if claim.attempt < job.max_attempts or infrastructure:
                job.status, job.worker, job.queued_at, job.published_at = (
                    "queued", None, utcnow(), None)
                if infrastructure:  # the database failed, not the job: not an attempt
                    job.attempts = claim.attempt - 1
                append_event(db, actor=f"worker:{worker}", action="job.requeued",
                             subject_type="job", subject_id=job.id, network_id=job.network_id,
                             details={"attempt": claim.attempt, "error": repr(exc)[:500],
                                      "database_fault": infrastructure})
                return "requeued"
            _finish_failed(db, job, {"reason": "internal_error", "message": repr(exc)[:2000]},
                           worker)
            return "failed"


def store_outcome(db: Session, claim: Claim, outcome: Outcome) -> None:
    """Write the result, its JSON QA report and the calibration version (with their audit
    events), in the caller's transaction, before :func:`mark_succeeded`.

    The job report's verdict goes into the summary (``qa_verdict``) and, with its checks
    and tolerances, onto the new version: one verdict per computation. Idempotent per job:
    if an earlier attempt of this job stored its outcome, nothing is written again.
    """
    job = db.get(Job, claim.job_id)
    if db.execute(select(JobResult.id).where(JobResult.job_id == job.id)).first():
        return
    sess = db.get(MeasurementSession, job.session_id)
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


def mark_succeeded(db: Session, claim: Claim) -> None:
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


def _still_owned(db: Session, claim: Claim) -> bool:
    row = db.execute(select(Job).where(_owned(claim)).with_for_update()).scalar_one_or_none()
    return row is not None


def _fail(claim: Claim, error: dict) -> str:
    with unit_of_work() as db:
        if not _still_owned(db, claim):
            return "lost"
        _finish_failed(db, db.get(Job, claim.job_id), error, claim.worker)
    return "failed"


def _finish_failed(db: Session, job: Job, error: dict, worker: str) -> None:
    now = utcnow()
    job.status, job.error, job.finished_at = "failed", error, now
    if job.started_at:
        job.duration_s = (now - job.started_at).total_seconds()
    append_event(db, actor=f"worker:{worker}", action="job.failed", subject_type="job",
                 subject_id=job.id, network_id=job.network_id, details=error)


def _small(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if isinstance(v, int | float | str | bool | None)}


def versions_needing_reports(limit: int = 5) -> list[str]:
    """Versions older than ``stale_after_s`` whose report was never stored, and versions
    whose stored report predates their life-cycle state (approved, activated ... since)."""
    from service.registry.export import versions_missing_reports, versions_with_stale_reports

    older = utcnow() - timedelta(seconds=get_settings().stale_after_s)
    with unit_of_work() as db:
        missing = versions_missing_reports(db, older, limit)
        return missing + versions_with_stale_reports(db, max(limit - len(missing), 0))


def backfill_version_reports(limit: int = 5) -> int:
    """Render reports of versions whose worker died before doing so, and refresh reports
    whose version changed state; returns how many versions got documents written."""
    return sum(_store_version_report(version_id) > 0
               for version_id in versions_needing_reports(limit))


def _store_version_report(version_id: str) -> int:
    """Render the new version's report in the worker, after the version committed (or
    refresh its state). Outside any transaction so no lock is held while rendering.
    Idempotent; if it fails the job still succeeds and :func:`backfill_version_reports`
    renders it later. Returns how many documents were written."""
    from service.registry.export import store_version_documents

    try:
        return store_version_documents(version_id)
    except Exception:
        log.exception("could not render the report of calibration version %s", version_id)
        return 0


def get_job(db: Session, job_id: str) -> Job:
    job = db.get(Job, job_id)
    if job is None:
        raise NotFound(f"job {job_id!r} not found")
    return job


def get_result(db: Session, job_id: str) -> JobResult | None:
    return db.execute(select(JobResult).where(JobResult.job_id == job_id)).scalar_one_or_none()


def list_jobs(db: Session, *, site: str, network_id: str | None = None,
              status: str | None = None, kind: str | None = None, limit: int = 50,
              cursor: str | None = None) -> tuple[list[Job], str | None]:
    """The site's jobs, newest first, one keyset page: (rows, next_cursor or None)."""
    stmt = (select(Job).where(Job.network_id.in_(site_network_ids(site)))
            .order_by(Job.created_at.desc(), Job.id.desc()).limit(limit))
    if kind:
        stmt = stmt.where(Job.kind == kind)
    if network_id:
        stmt = stmt.where(Job.network_id == network_id)
    if status:
        stmt = stmt.where(Job.status == status)
    if cursor:
        at, after_id = decode_cursor(cursor, datetime, str)
        stmt = stmt.where(or_(Job.created_at < at, and_(Job.created_at == at,
                                                        Job.id < after_id)))
    rows = list(db.execute(stmt).scalars())
    last = rows[-1] if len(rows) == limit else None
    return rows, encode_cursor(last.created_at, last.id) if last is not None else None
