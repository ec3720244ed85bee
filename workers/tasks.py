"""Thin Celery tasks: job id in -> the shared use case -> result stored in the database."""

from __future__ import annotations

import os
import socket

from celery.exceptions import SoftTimeLimitExceeded

from service.usecases.jobs import JobTimeout, backfill_version_reports, execute_job
from workers.celery_app import app


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


@app.task(name="lvmcal.run_job", bind=True, acks_late=True)
def run_job(self, job_id: str) -> str:
    """Run job ``job_id`` once; a duplicate delivery finds it claimed or finished and skips."""
    return execute_job(job_id, worker_name(), timeout_errors=(JobTimeout, SoftTimeLimitExceeded))


@app.task(name="lvmcal.backfill_version_reports", acks_late=True)
def backfill_reports() -> int:
    """Render the reports of versions whose worker died before rendering them."""
    return backfill_version_reports()
