"""Getting job ids to workers, only after the job row is committed.

Embedded: nothing to send, the runner polls the jobs table. Distributed: a Celery message
carries the job id; ``published_at`` on the job row is the outbox mark (null: never sent).
Every send goes through :func:`workers.celery_app.get_publisher`: no retries and a
``publish_timeout_s`` connect / socket bound, so a broker that is down costs an upload about
that much in the thread pool, never the event loop, and the upload still answers 202.

The reconciler (:class:`Reconciler`, one pass: :func:`reconcile_once`) re-sends

* a queued job never sent (``published_at`` null), or sent longer ago than the visibility
  window (``republish_after_s``, default the broker's visibility timeout: within it a sent
  message is either waiting or delivered and will be redelivered by the broker itself);
* a running job whose heartbeat is older than ``stale_after_s`` *and* whose last send is
  older than ``stale_after_s`` (its worker died: once per stale window, not every pass);
* every queued job once more when the broker restarted (Redis ``run_id`` changed since the
  previous pass: its messages may be lost).

Each send stamps the job's ``published_at``, so a job is re-sent at most once per window
whatever the backlog. Duplicates are harmless anyway: a job is claimed by a conditional
update. The same pass asks a worker to render version reports that are missing or older
than their version's life-cycle state (:func:`request_report_refresh` asks at once, after a
transition).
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


def _publisher():
    from workers.celery_app import get_publisher

    return get_publisher()


def publish_job(job_id: str) -> bool:
    """Send the job id to the broker (distributed mode) once, bounded by
    ``publish_timeout_s``, and stamp ``published_at``; False if it could not be sent (the
    job stays unsent for the reconciler). Never raises: it runs after the upload's commit."""
    settings = get_settings()
    if not settings.distributed:
        return True
    try:
        _publisher().send_task(TASK_NAME, args=[job_id], retry=False)
    except Exception as exc:
        log.warning("publishing job %s failed (%s); the reconciler will send it", job_id,
                    type(exc).__name__)
        return False
    try:
        with unit_of_work() as db:
            db.execute(update(Job).where(Job.id == job_id).values(published_at=utcnow())
                       .execution_options(synchronize_session=False))
    except Exception:  # sent, not stamped: at worst the reconciler sends it once more
        log.warning("job %s sent but published_at not stored", job_id, exc_info=True)
    return True


def publish_report(job_id: str) -> bool:
    """Distributed: send the rendering of a succeeded job's documents to the workers (after
    the jobs already queued); best effort: the reconciler re-sends due renderings."""
    if not get_settings().distributed:
        return True
    try:
        _publisher().send_task(RENDER_TASK, args=[job_id], retry=False)
        return True
    except Exception:
        log.warning("publishing the report of job %s failed; the reconciler will retry",
                    job_id, exc_info=True)
        return False


def republish_window_s() -> float:
    """A queued job is re-sent at most once per this many seconds (``republish_after_s``,
    default the broker's visibility timeout)."""
    s = get_settings()
    if s.republish_after_s:
        return s.republish_after_s
    from workers.celery_app import visibility_timeout_s

    return visibility_timeout_s()


def jobs_to_republish(limit: int = 100, *, all_queued: bool = False,
                      after: tuple | None = None) -> list[str]:
    """Queued jobs never sent or last sent before the visibility window, and running jobs
    gone silent and not sent for ``stale_after_s`` (oldest first). ``all_queued``: every
    queued job (after a broker restart), paged by ``after`` = (queued_at, id) of the last."""
    s = get_settings()
    now = utcnow()
    with unit_of_work() as db:
        if all_queued:
            stmt = select(Job.id, Job.queued_at).where(Job.status == "queued")
            if after is not None:
                stmt = stmt.where(or_(Job.queued_at > after[0],
                                      and_(Job.queued_at == after[0], Job.id > after[1])))
            rows = db.execute(stmt.order_by(Job.queued_at, Job.id).limit(limit)).all()
            return [tuple(r) for r in rows]
        stale = now - timedelta(seconds=s.stale_after_s)
        # a job committed a moment ago is being sent by its own request: give that send its
        # time (twice the publish timeout) before the reconciler sends a second message
        grace = now - timedelta(seconds=2 * s.publish_timeout_s + 1)
        stmt = select(Job.id).where(or_(
            and_(Job.status == "queued",
                 or_(and_(Job.published_at.is_(None), Job.queued_at < grace),
                     Job.published_at < now - timedelta(seconds=republish_window_s()))),
            and_(Job.status == "running", Job.heartbeat_at < stale,
                 or_(Job.published_at.is_(None), Job.published_at < stale)),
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
        _publisher().send_task("lvmcal.backfill_version_reports", retry=False)
    except Exception:
        log.warning("could not ask for a report refresh; the reconciler will", exc_info=True)


def broker_run_id() -> str | None:
    """The broker's identity for this run (Redis ``INFO server`` ``run_id``: new at every
    restart), or None when it cannot be read (bounded by ``publish_timeout_s``)."""
    s = get_settings()
    if not (s.broker_url or "").startswith(("redis://", "rediss://", "unix://")):
        return None
    try:
        import redis

        t = s.publish_timeout_s
        client = redis.Redis.from_url(s.broker_url, socket_connect_timeout=t, socket_timeout=t)
        try:
            return str(client.info("server").get("run_id") or "") or None
        finally:
            client.close()
    except Exception as exc:
        log.info("broker run_id not readable (%s)", type(exc).__name__)
        return None


class ReconcilerState:
    """What the reconciler remembers between passes: the broker's last run_id, whether a
    re-send of every queued job is owed (broker restarted), and how many jobs it sent."""

    def __init__(self) -> None:
        self.run_id: str | None = None
        self.resend_all = False
        self.sent_total = 0
        self.passes = 0

    def observe_broker(self, run_id: str | None) -> None:
        if run_id is None:  # broker unreachable: decide when it answers again
            return
        if self.run_id is not None and run_id != self.run_id:
            log.warning("broker restarted (run_id %s -> %s): re-sending every queued job once",
                        self.run_id, run_id)
            self.resend_all = True
        self.run_id = run_id


_STATE = ReconcilerState()


def _resend_all_queued() -> tuple[int, bool]:
    """Send every queued job once (broker restart); (sent, complete)."""
    sent, after = 0, None
    while True:
        page = jobs_to_republish(500, all_queued=True, after=after)
        for job_id, _queued_at in page:
            if not publish_job(job_id):
                return sent, False  # broker gone again: retry the whole re-send next pass
            sent += 1
        if len(page) < 500:
            return sent, True
        after = (page[-1][1], page[-1][0])  # (queued_at, id) of the last


def reconcile_once(state: ReconcilerState | None = None) -> int:
    """One reconciler pass; returns how many job ids were (re)sent."""
    if not get_settings().distributed:
        return 0
    state = _STATE if state is None else state
    state.passes += 1
    sent = 0
    state.observe_broker(broker_run_id())
    if state.resend_all:
        n, complete = _resend_all_queued()
        sent += n
        state.resend_all = not complete
    for job_id in jobs_to_republish():
        if not publish_job(job_id):
            break  # the broker is down: the rest waits for the next pass
        sent += 1
    state.sent_total += sent
    # renderings due and not claimed for a while (their message lost, their renderer dead)
    for job_id in renderings_to_republish():
        publish_report(job_id)
    if versions_needing_reports(limit=1):
        _publisher().send_task("lvmcal.backfill_version_reports", retry=False)
    from service.webhooks.dispatch import reconcile as reconcile_webhooks

    reconcile_webhooks()  # webhook deliveries due (retries, senders that died)
    return sent


class Reconciler:
    """Runs :func:`reconcile_once` every ``reconcile_every_s`` in a daemon thread, with its
    own :class:`ReconcilerState`."""

    def __init__(self) -> None:
        self.state = ReconcilerState()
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
                n = reconcile_once(self.state)
                if n:
                    log.info("reconciler sent %d job(s) (%d in all)", n, self.state.sent_total)
            except Exception:
                log.warning("reconciler pass failed", exc_info=True)
