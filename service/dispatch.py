"""Getting job ids to workers, only after the job row is committed.

Embedded: nothing to send, the runner polls the jobs table. Distributed: a Celery message
carries the job id; ``published_at`` on the job row is the outbox mark. The reconciler
re-sends jobs still queued after ``requeue_after_s`` and jobs whose worker went silent, so a
lost message or a dead worker never loses a job; duplicates are harmless because a job is
claimed by a conditional update. The same pass asks a worker to render version reports
that are missing or older than their version's life-cycle state (:func:`request_report_refresh`
asks at once, after a transition).
"""

from __future__ import annotations

import logging
import threading
from datetime import timedelta

from sqlalchemy import and_, or_, select, update

from service.db.engine import unit_of_work
from service.db.models import Job, utcnow
from service.settings import get_settings
from service.usecases.jobs import versions_needing_reports

log = logging.getLogger(__name__)
TASK_NAME = "lvmcal.run_job"
RENDER_TASK = "lvmcal.render_report"


def publish_job(job_id: str) -> bool:
    """Send the job id to the broker (distributed mode); False if it could not be sent."""
    settings = get_settings()
    if not settings.distributed:
        return True
    from workers.celery_app import get_celery

    try:
        get_celery().send_task(TASK_NAME, args=[job_id], retry=True,
                               retry_policy={"max_retries": 3, "interval_start": 0.2,
                                             "interval_step": 0.5, "interval_max": 2})
    except Exception:
        log.warning("publishing job %s failed; the reconciler will retry", job_id, exc_info=True)
        return False
    with unit_of_work() as db:
        db.execute(update(Job).where(Job.id == job_id).values(published_at=utcnow())
                   .execution_options(synchronize_session=False))
    return True


def publish_report(job_id: str) -> bool:
    """Distributed: send the rendering of a succeeded job's documents to the workers (after
    the jobs already queued); best effort: the reconciler re-sends due renderings."""
    if not get_settings().distributed:
        return True
    try:
        from workers.celery_app import get_celery

        get_celery().send_task(RENDER_TASK, args=[job_id])
        return True
    except Exception:
        log.warning("publishing the report of job %s failed; the reconciler will retry",
                    job_id, exc_info=True)
        return False


def jobs_to_republish(limit: int = 100) -> list[str]:
    """Queued jobs never sent or sent too long ago, and running jobs gone silent."""
    s = get_settings()
    now = utcnow()
    with unit_of_work() as db:
        stmt = select(Job.id).where(or_(
            and_(Job.status == "queued",
                 or_(Job.published_at.is_(None),
                     Job.published_at < now - timedelta(seconds=s.requeue_after_s))),
            and_(Job.status == "running",
                 Job.heartbeat_at < now - timedelta(seconds=s.stale_after_s)),
        )).order_by(Job.queued_at).limit(limit)
        return list(db.execute(stmt).scalars())


def renderings_to_republish(limit: int = 20) -> list[str]:
    """Succeeded jobs whose documents are still due ``requeue_after_s`` after the job
    finished (or after their last claim)."""
    from service.usecases.reports import due_for_rendering

    s = get_settings()
    old = utcnow() - timedelta(seconds=s.requeue_after_s)
    with unit_of_work() as db:
        stmt = select(Job.id).where(due_for_rendering(), Job.finished_at < old, or_(
            Job.report_claimed_at.is_(None), Job.report_claimed_at < old)
        ).order_by(Job.finished_at).limit(limit)
        return list(db.execute(stmt).scalars())


def request_report_refresh() -> None:
    """Distributed: ask a worker now to bring version reports up to their versions' state
    (after an approval, activation ...); best effort, the reconciler asks again anyway.
    Embedded: the runner does so whenever it is idle."""
    if not get_settings().distributed:
        return
    try:
        from workers.celery_app import get_celery

        get_celery().send_task("lvmcal.backfill_version_reports")
    except Exception:
        log.warning("could not ask for a report refresh; the reconciler will", exc_info=True)


def reconcile_once() -> int:
    """One reconciler pass; returns how many job ids were (re)sent."""
    if not get_settings().distributed:
        return 0
    sent = 0
    for job_id in jobs_to_republish():
        sent += publish_job(job_id)
    # renderings due and not claimed for a while (their message lost, their renderer dead)
    for job_id in renderings_to_republish():
        publish_report(job_id)
    if versions_needing_reports(limit=1):
        from workers.celery_app import get_celery

        get_celery().send_task("lvmcal.backfill_version_reports")
    from service.webhooks.dispatch import reconcile as reconcile_webhooks

    reconcile_webhooks()  # webhook deliveries due (retries, senders that died)
    return sent


class Reconciler:
    """Runs :func:`reconcile_once` every ``reconcile_every_s`` in a daemon thread."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="reconciler")

    def start(self) -> Reconciler:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        period = get_settings().reconcile_every_s
        while not self._stop.wait(period):
            try:
                n = reconcile_once()
                if n:
                    log.info("reconciler re-sent %d job(s)", n)
            except Exception:
                log.warning("reconciler pass failed", exc_info=True)
