"""Thin Celery tasks: job id in -> the shared use case -> result stored in the database."""

from __future__ import annotations

import os
import socket

from celery.exceptions import SoftTimeLimitExceeded
from structlog.contextvars import bound_contextvars

from service.usecases.jobs import JobTimeout, backfill_version_reports, execute_job
from service.usecases.reports import render_due_reports, render_report
from workers.celery_app import app


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


#: retries of a job message while the database is unavailable (backing off to 30 s each)
DB_RETRIES = 40


def database_unavailable(exc: BaseException) -> bool:
    """The database is down, read-only or full (a 503 for the API): worth trying later."""
    from service.api.problems import classify_database_error

    kind = classify_database_error(exc)
    return kind is not None and kind[0] == 503


@app.task(name="lvmcal.run_job", bind=True, acks_late=True)
def run_job(self, job_id: str) -> str:
    """Run job ``job_id`` once; a duplicate delivery finds it claimed or finished and skips.
    A succeeded job's documents are queued behind the jobs already waiting. While the
    database is unavailable the message is retried with back-off rather than acknowledged
    as done (the job row, unreachable, could not say it is still to do); a job it had
    claimed is re-sent by the reconciler once its heartbeat is stale."""
    with bound_contextvars(job_id=job_id):  # on every log line of the job
        try:
            outcome = execute_job(job_id, worker_name(),
                                  timeout_errors=(JobTimeout, SoftTimeLimitExceeded))
        except Exception as exc:
            if not database_unavailable(exc):
                raise
            n = self.request.retries
            raise self.retry(exc=exc, countdown=min(1.0 * 2 ** n, 30.0),
                             max_retries=DB_RETRIES) from None
        if outcome == "succeeded":
            from service.dispatch import publish_report

            publish_report(job_id)
    return outcome


@app.task(name="lvmcal.render_report", acks_late=True)
def render_job_report(job_id: str | None = None) -> str:
    """Render the documents of job ``job_id`` (or of the oldest due job); idempotent."""
    if job_id is None:
        return str(render_due_reports())
    with bound_contextvars(job_id=job_id):
        return render_report(job_id)


@app.task(name="lvmcal.backfill_version_reports", acks_late=True)
def backfill_reports() -> int:
    """Render the reports of versions whose worker died before rendering them."""
    return backfill_version_reports()


@app.task(name="lvmcal.deliver_webhooks", acks_late=True)
def deliver_webhooks() -> int:
    """Send the due webhook deliveries (claimed one by one; duplicates find none due)."""
    from service.webhooks.delivery import deliver_due

    return deliver_due(worker_name())
