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


@app.task(name="lvmcal.run_job", bind=True, acks_late=True)
def run_job(self, job_id: str) -> str:
    """Run job ``job_id`` once; a duplicate delivery finds it claimed or finished and skips.
    A succeeded job's documents are queued behind the jobs already waiting."""
    with bound_contextvars(job_id=job_id):  # on every log line of the job
        outcome = execute_job(job_id, worker_name(),
                              timeout_errors=(JobTimeout, SoftTimeLimitExceeded))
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
