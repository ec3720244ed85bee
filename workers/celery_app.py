"""Celery application (distributed mode). Settings chosen so that no accepted job is lost:

* ``task_acks_late`` + ``task_reject_on_worker_lost``: a message is acknowledged only after
  the task returns; a worker killed mid-task leaves it to be redelivered;
* ``worker_prefetch_multiplier=1``: a worker holds one message at a time;
* ``visibility_timeout`` above the longest job's time limit, so Redis does not redeliver a
  message that is still being worked on;
* no result backend: results live in the database with the job row;
* publishing (the API's uploads and reconciler, a worker's report messages) goes through
  :func:`get_publisher`: no retries and a short connect / socket timeout, so a broker that
  is down costs a request about ``publish_timeout_s`` at most, in the thread pool; the job
  keeps ``published_at`` null and the reconciler sends it later (the outbox).

Start a worker: ``celery -A workers.celery_app worker --concurrency 2``.
"""

from __future__ import annotations

from functools import lru_cache

from celery import Celery
from celery.signals import setup_logging, worker_process_init
from kombu import Queue

from service.settings import get_settings

#: job messages; ``lvmcal.render_report`` / backfill messages go to REPORTS_QUEUE. A worker
#: started without ``-Q`` consumes both, jobs first; ``lvmcal serve`` starts N job workers
#: (``-Q lvmcal``) and one report worker (``-Q lvmcal.reports``), like the embedded mode.
JOBS_QUEUE = "lvmcal"
REPORTS_QUEUE = "lvmcal.reports"


def visibility_timeout_s() -> float:
    """How long Redis keeps a delivered, unacknowledged message before delivering it again
    (above the longest job); the reconciler re-sends a queued job at most once per this."""
    s = get_settings()
    return float(int(2 * s.job_time_limit_s + 300))


def publish_timeout_s() -> float:
    """The bound of one publish: connect and socket timeout towards the broker."""
    return get_settings().publish_timeout_s


def make_celery(*, publisher: bool = False) -> Celery:
    """The worker's application, or (``publisher``) one that only sends, with bounded
    connect / socket timeouts and no connection retries."""
    s = get_settings()
    app = Celery("lvmcal-publisher" if publisher else "lvmcal",
                 broker=s.broker_url or "redis://127.0.0.1:6379/0",
                 include=[] if publisher else ["workers.tasks", "workers.heartbeat"],
                 set_as_current=not publisher)
    transport = {"visibility_timeout": int(visibility_timeout_s()),
                 "queue_order_strategy": "priority"}
    if publisher:
        t = publish_timeout_s()
        transport.update(socket_connect_timeout=t, socket_timeout=t, max_retries=0,
                         retry_on_timeout=False)
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_ignore_result=True,
        result_backend=None,
        task_time_limit=s.job_time_limit_s + 30,
        task_soft_time_limit=s.job_time_limit_s,
        # jobs before documents: a worker that listens to both queues takes a job first
        # (kombu's "priority" order polls the queues in the order given)
        broker_transport_options=transport,
        broker_connection_retry_on_startup=True,
        task_default_queue=JOBS_QUEUE,
        task_queues=(Queue(JOBS_QUEUE), Queue(REPORTS_QUEUE)),
        task_routes={"lvmcal.render_report": {"queue": REPORTS_QUEUE},
                     "lvmcal.backfill_version_reports": {"queue": REPORTS_QUEUE},
                     "lvmcal.deliver_webhooks": {"queue": REPORTS_QUEUE}},
        worker_hijack_root_logger=False,
        task_serializer="json",
        accept_content=["json"],
    )
    if publisher:
        app.conf.update(broker_connection_timeout=publish_timeout_s(),
                        broker_connection_retry=False, broker_connection_max_retries=0)
    return app


@lru_cache
def get_celery() -> Celery:
    return make_celery()


@lru_cache
def get_publisher() -> Celery:
    """The application :mod:`service.dispatch` sends with (bounded, never retrying)."""
    return make_celery(publisher=True)


app = get_celery()


@setup_logging.connect
def _structured_logging(loglevel=None, **_kwargs) -> None:
    """Celery's logs as one JSON object per line with secrets masked, like the API's
    (connecting this signal makes Celery skip its own logging set-up)."""
    from service.logging import configure_logging

    configure_logging(level=loglevel or None)


@worker_process_init.connect
def _fresh_engine(**_kwargs) -> None:
    """Forked pool processes must not reuse the parent's database connections."""
    from service.db.engine import reset_engine
    from service.reports.pdf import warm_up

    reset_engine()
    warm_up()  # one-off rendering costs paid before the first job (bench/README.md)
