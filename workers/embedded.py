"""The embedded job runner: polls the jobs table, needs no broker.

Jobs come first; when none waits, the runner sends due webhook deliveries
(:mod:`service.webhooks`), renders the documents of succeeded jobs
(:mod:`service.usecases.reports`), then refreshes version reports.

Several runners (processes, machines sharing the database) can poll at once: a job is
claimed by a conditional update, so each runs exactly once. The time limit is enforced
with SIGALRM; SIGTERM lets the current job finish, then the runner exits. The runner's row in
the ``runners`` table is its heartbeat (:mod:`workers.heartbeat`), refreshed by a thread
while a job runs too; readiness needs one (``lvmcal serve`` restarts a runner that dies).
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import time
from contextlib import contextmanager

from structlog.contextvars import bound_contextvars

from service.db.engine import unit_of_work
from service.settings import get_settings
from service.usecases.jobs import (
    JobTimeout,
    backfill_version_reports,
    claimable_job_ids,
    execute_job,
)
from service.usecases.reports import render_due_reports
from service.webhooks.delivery import deliver_due
from workers.heartbeat import RunnerHeartbeat

log = logging.getLogger(__name__)


@contextmanager
def time_limit(seconds: float):
    """Raise JobTimeout in the main thread after ``seconds``."""

    def _expire(_sig, _frame):
        raise JobTimeout(f"time limit of {seconds:g} s exceeded")

    old = signal.signal(signal.SIGALRM, _expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


ROLES = ("all", "jobs", "reports")


class EmbeddedRunner:
    """``role``: "jobs" runs jobs only, "reports" renders documents only (so a job never
    waits behind a PDF), "all" does both, jobs first (a standalone runner)."""

    def __init__(self, name: str | None = None, role: str = "all"):
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        self.name = name or f"embedded:{socket.gethostname()}:{os.getpid()}"
        self.role = role
        self.stopping = False

    def _on_term(self, _sig, _frame) -> None:
        log.info("runner %s stopping after the current job", self.name)
        self.stopping = True

    def run_once(self) -> int:
        """Try every claimable job once; returns how many this runner executed."""
        with unit_of_work() as db:
            ids = claimable_job_ids(db)
        done = 0
        limit = get_settings().job_time_limit_s
        for job_id in ids:
            if self.stopping:
                break
            with bound_contextvars(job_id=job_id):  # on every log line of the job
                with time_limit(limit):
                    outcome = execute_job(job_id, self.name)
                if outcome != "skipped":
                    log.info("job %s: %s", job_id, outcome)
                    done += 1
        return done

    def run_forever(self) -> None:
        signal.signal(signal.SIGTERM, self._on_term)
        signal.signal(signal.SIGINT, self._on_term)
        idle = get_settings().poll_interval_s
        from sqlalchemy.engine import make_url

        from service.reports.pdf import warm_up

        url = make_url(get_settings().sqlalchemy_url).render_as_string(hide_password=True)
        log.info("embedded runner %s (%s) polling %s", self.name, self.role, url)
        if self.role != "jobs":
            warm_up()  # one-off rendering costs paid before the first report (bench/README.md)
        if self.stopping:  # stopped before the first pass: nothing to announce
            return
        # the runners table says this process is alive (readiness), also during a long job
        beat = RunnerHeartbeat("embedded", self.role, self.name).start()
        try:
            while not self.stopping:
                beat.tick()
                try:
                    with beat.busy():
                        worked = self._pass()
                    if not worked:
                        time.sleep(idle)
                except Exception:
                    log.exception("runner pass failed; retrying")
                    time.sleep(1.0)
        finally:
            beat.stop()

    def _pass(self) -> bool:
        """One pass: jobs first; due webhook deliveries and documents (HTML / PDF) when no
        job waits; then version reports to bring up to their versions' state."""
        if self.role != "reports" and self.run_once():
            return True
        return bool(self.role != "jobs" and (deliver_due(self.name, 1) or render_due_reports()
                                             or backfill_version_reports()))
