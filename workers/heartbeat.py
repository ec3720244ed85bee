"""Runner heartbeats: a worker process says it is alive in the ``runners`` table.

:class:`RunnerHeartbeat` upserts the process's row every ``heartbeat_s`` from a daemon
thread, so a runner busy with a job of several minutes (embedded), or a Celery worker whose
pool processes are all busy (the thread runs in the worker's main process), keeps beating.
Readiness (:mod:`service.api.routes.health`) needs a job runner that beat within
``stale_after_s``. On a clean exit the row is deleted (marked stopped if it may not be).

The embedded runner also says when its loop last moved (:meth:`RunnerHeartbeat.tick`) and
when it is inside a bounded piece of work (:meth:`RunnerHeartbeat.busy`): a loop stuck
outside a job for ``stale_after_s`` stops the beats, so readiness does not report a hung
runner as alive. A job is bounded by its time limit (SIGALRM), so while busy the beats go on
for up to ``job_time_limit_s + stale_after_s``.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from contextlib import contextmanager
from datetime import timedelta
from functools import lru_cache

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy import Engine, delete, insert, update
from sqlalchemy.pool import NullPool

from service.db.models import RUNNER_KINDS, RUNNER_ROLES, Runner, utcnow
from service.settings import get_settings

log = logging.getLogger(__name__)

#: rows silent this long are deleted by the next runner that registers (seconds)
PRUNE_AFTER_S = 3600.0


class RunnerSettings(BaseSettings):
    """How ``lvmcal serve`` restarts a runner process that exited (prefix LVMCAL_RUNNER_)."""

    model_config = SettingsConfigDict(env_prefix="LVMCAL_RUNNER_", extra="ignore")

    restart_backoff_s: float = Field(1.0, gt=0, description="Wait before the first restart.")
    restart_backoff_max_s: float = Field(30.0, gt=0, description="Longest wait (doubling).")
    steady_s: float = Field(60.0, gt=0, description="A runner up this long starts again "
                            "from the first wait when it dies.")


@lru_cache
def runner_settings() -> RunnerSettings:
    """The supervision settings (cached; tests clear the cache to change them)."""
    return RunnerSettings()


def _private_engine() -> Engine:
    """An engine holding no connection between beats (a Celery main process forks pool
    processes after the thread started: they must not inherit an open connection)."""
    from sqlalchemy import create_engine

    url = get_settings().sqlalchemy_url
    args = {"timeout": 30} if url.startswith("sqlite") else {}
    return create_engine(url, poolclass=NullPool, connect_args=args)


class RunnerHeartbeat:
    """The heartbeat of one worker process; ``start()`` registers it, ``stop()`` removes it.

    ``engine``: None = the process's engine (:func:`service.db.engine.get_engine`);
    ``private=True``: an engine of its own without a pool (Celery's forking main process).
    """

    def __init__(self, kind: str, role: str, name: str | None = None, *,
                 private: bool = False):
        if kind not in RUNNER_KINDS or role not in RUNNER_ROLES:
            raise ValueError(f"kind must be one of {RUNNER_KINDS} and role one of "
                             f"{RUNNER_ROLES}, got {kind!r}, {role!r}")
        self.host = socket.gethostname()
        self.pid = os.getpid()
        self.name = name or f"{kind}:{self.host}:{self.pid}"
        self.kind, self.role = kind, role
        self._engine = _private_engine() if private else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._tick = time.monotonic()
        self._busy = 0
        self.beats = 0

    # -- the loop's side ------------------------------------------------------------------
    def tick(self) -> None:
        """The runner's loop moved (call once per pass)."""
        self._tick = time.monotonic()

    @contextmanager
    def busy(self):
        """Inside a bounded piece of work (a job, a report): beats go on without ticks."""
        self._busy += 1
        self.tick()
        try:
            yield
        finally:
            self._busy -= 1
            self.tick()

    def loop_alive(self) -> bool:
        s = get_settings()
        grace = s.job_time_limit_s + s.stale_after_s if self._busy else s.stale_after_s
        return time.monotonic() - self._tick < grace

    # -- the database side ------------------------------------------------------------------
    def _connect(self):
        if self._engine is not None:
            return self._engine.begin()
        from service.db.engine import get_engine

        return get_engine().begin()

    def beat(self, first: bool = False) -> None:
        """Upsert this runner's row (portable: UPDATE, INSERT when it is not there);
        ``first``: (re)started now, by this process (a restarted Celery worker keeps its
        node name, so its row)."""
        now = utcnow()
        values = dict(heartbeat_at=now, stopped_at=None)
        if first:
            values.update(kind=self.kind, role=self.role, host=self.host, pid=self.pid,
                          started_at=now)
        with self._connect() as conn:
            hit = conn.execute(update(Runner).where(Runner.id == self.name)
                               .values(**values)).rowcount
            if not hit:
                conn.execute(insert(Runner).values(
                    id=self.name, kind=self.kind, role=self.role, host=self.host,
                    pid=self.pid, started_at=now, heartbeat_at=now))
        self.beats += 1

    def _prune(self) -> None:
        old = utcnow() - timedelta(seconds=max(PRUNE_AFTER_S, 10 * get_settings().stale_after_s))
        with self._connect() as conn:
            conn.execute(delete(Runner).where(Runner.heartbeat_at < old))

    def _run(self) -> None:
        period = get_settings().heartbeat_s
        while not self._stop.wait(period):
            if not self.loop_alive():
                log.warning("runner %s: loop silent; heartbeat withheld", self.name)
                continue
            try:
                self.beat()
            except Exception:
                log.warning("runner %s: heartbeat failed", self.name, exc_info=True)

    def start(self) -> RunnerHeartbeat:
        """Register (one beat now; the thread retries if the database refuses it) and
        beat from a daemon thread."""
        try:
            self.beat(first=True)
            self._prune()
        except Exception:  # database away (retried) or a role without DELETE (rows go stale)
            log.warning("runner %s: first heartbeat or pruning failed", self.name,
                        exc_info=True)
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"heartbeat-{self.role}")
        self._thread.start()
        log.info("runner %s (%s, %s) registered; heartbeat every %g s", self.name,
                 self.kind, self.role, get_settings().heartbeat_s)
        return self

    def stop(self) -> None:
        """Stop beating and remove the row (mark it stopped when it may not be deleted)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        try:
            with self._connect() as conn:
                conn.execute(delete(Runner).where(Runner.id == self.name))
        except Exception:
            try:
                with self._connect() as conn:
                    conn.execute(update(Runner).where(Runner.id == self.name)
                                 .values(stopped_at=utcnow()))
            except Exception:
                log.warning("runner %s: could not deregister", self.name, exc_info=True)
        if self._engine is not None:
            self._engine.dispose()


def celery_role(queues) -> str:
    """The role of a Celery worker consuming ``queues`` (names)."""
    from workers.celery_app import JOBS_QUEUE, REPORTS_QUEUE

    names = set(queues)
    if JOBS_QUEUE in names:
        return "all" if REPORTS_QUEUE in names else "jobs"
    return "reports"


_celery_beat: RunnerHeartbeat | None = None


def start_celery_heartbeat(sender=None, **_kwargs) -> RunnerHeartbeat | None:
    """``worker_ready`` handler (the worker's main process): beat as ``celery:<nodename>``
    with the role its queues give. Idempotent."""
    global _celery_beat
    if _celery_beat is not None:
        return _celery_beat
    try:
        queues = [q.name for q in sender.task_consumer.queues]
    except AttributeError:  # no consumer to ask: both queues (a worker without -Q)
        queues = ["lvmcal", "lvmcal.reports"]
    node = getattr(sender, "hostname", None) or f"{socket.gethostname()}:{os.getpid()}"
    _celery_beat = RunnerHeartbeat("celery", celery_role(queues), f"celery:{node}",
                                   private=True).start()
    return _celery_beat


def stop_celery_heartbeat(**_kwargs) -> None:
    """``worker_shutdown`` handler."""
    global _celery_beat
    if _celery_beat is not None:
        _celery_beat.stop()
        _celery_beat = None


def connect_celery_signals() -> None:
    """Beat from a Celery worker's main process: ``worker_ready`` starts, ``worker_shutdown``
    stops. Done on import, so ``celery worker -I workers.heartbeat`` (``lvmcal serve``) or
    importing this module from the Celery app is enough (connecting twice is a no-op)."""
    from celery.signals import worker_ready, worker_shutdown

    worker_ready.connect(start_celery_heartbeat, weak=False)
    worker_shutdown.connect(stop_celery_heartbeat, weak=False)


connect_celery_signals()
