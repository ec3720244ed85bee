"""Metrics read from the database when Prometheus scrapes ``/metrics``.

The jobs table is the system of record in both deployments, and jobs run in other
processes -- the embedded runners, or Celery workers on other machines. Counting in the
process that runs a job would need Prometheus' multiprocess mode (one machine only, files
on a shared directory) or a scrape target per worker. Reading the table at scrape time is
correct across machines and processes, survives restarts, and costs a few aggregate queries
per scrape. So :class:`DatabaseCollector` exposes:

``lvmcal_jobs{status}`` (gauge)
    jobs per status; ``status="queued"`` is the queue depth. Every status is present (0).
``lvmcal_jobs_oldest_queued_age_seconds`` (gauge)
    age of the oldest queued job (0 when none waits): a stuck queue, not only a long one.
``lvmcal_reports_backlog`` (gauge)
    jobs whose documents (HTML / PDF) are still to render: ``report_status`` pending or
    rendering.
``lvmcal_job_duration_seconds{kind,status}`` (summary)
    run time (``jobs.duration_s``) of finished jobs. As in any Prometheus summary,
    ``_count`` and ``_sum`` are cumulative -- over every finished job in the table, so they
    only grow and ``rate(_sum) / rate(_count)`` is the mean over any range -- while the
    ``quantile="0.5"`` / ``"0.95"`` samples describe a sliding window: the jobs finished in
    the last :data:`DURATION_WINDOW_S` seconds (at most :data:`DURATION_WINDOW_ROWS` of
    them, the newest), NaN when none finished in the window. Jobs that failed before
    running have no duration and are not counted.
``lvmcal_webhook_deliveries{state}`` (gauge), ``lvmcal_webhook_failures_total`` (counter)
    deliveries per state (``pending`` = the webhook queue), and failed delivery attempts
    (``webhook_attempts`` with outcome ``failed``), when the webhook models define the
    tables (:mod:`service.db.webhook_models`); without them there are no webhook metrics,
    and while their migration is not applied the "webhooks" source is down.
``lvmcal_metrics_source_up{source}`` (gauge)
    1 when the source's queries succeeded, 0 when they failed (its metrics are then absent
    from this scrape and the error is logged; ``/metrics`` still answers 200).

Every query is an aggregate over the jobs table (``GROUP BY kind, status``, a count on the
indexed ``report_status``, ``min(queued_at)`` on the ``(status, queued_at)`` index) or a
bounded read of the recent window; the webhook ones are a ``GROUP BY status`` and a count
of failed attempts. Each source runs on its own connection, so one that fails
(say, the webhook table is not migrated yet) leaves the others' metrics in place.
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from collections.abc import Callable, Iterator
from datetime import timedelta

from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    Metric,
    SummaryMetricFamily,
)
from sqlalchemy import Connection, MetaData, Table, func, select

from service.db.models import JOB_STATUSES, Job, utcnow

log = logging.getLogger(__name__)

#: the sliding window of the duration quantiles, seconds
DURATION_WINDOW_S = 900.0
#: at most this many of the window's newest jobs go into the quantiles
DURATION_WINDOW_ROWS = 10_000
QUANTILES = (0.5, 0.95)
REPORT_BACKLOG_STATES = ("pending", "rendering")

#: the webhook tables (:mod:`service.db.webhook_models`) and the columns read from them
WEBHOOK_DELIVERIES_TABLE, WEBHOOK_ATTEMPTS_TABLE = "webhook_deliveries", "webhook_attempts"
#: attempts with this outcome are failures (an endpoint that answered non-2xx, or could
#: not be reached in time); ``lease_expired`` (the sending worker died) is not
WEBHOOK_FAILED_OUTCOME = "failed"



def quantile(sorted_values: list[float], q: float) -> float:
    """Linear interpolation between closest ranks (numpy's default); NaN when empty."""
    if not sorted_values:
        return math.nan
    pos = q * (len(sorted_values) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


def job_families(conn: Connection, *, window_s: float = DURATION_WINDOW_S) -> list[Metric]:
    """Queue depth, report backlog and job durations (see the module docstring)."""
    t = Job.__table__
    now = utcnow()
    by_status = dict.fromkeys(JOB_STATUSES, 0)
    totals: dict[tuple[str, str], tuple[int, float]] = {}
    for kind, status, n, n_timed, total in conn.execute(
            select(t.c.kind, t.c.status, func.count(), func.count(t.c.duration_s),
                   func.coalesce(func.sum(t.c.duration_s), 0.0))
            .group_by(t.c.kind, t.c.status)):
        by_status[status] = by_status.get(status, 0) + n
        if n_timed:
            totals[(kind, status)] = (n_timed, float(total))

    jobs = GaugeMetricFamily("lvmcal_jobs", "Jobs per status (queued = the queue depth).",
                             labels=["status"])
    for status, n in by_status.items():
        jobs.add_metric([status], n)

    oldest = conn.execute(select(func.min(t.c.queued_at))
                          .where(t.c.status == "queued")).scalar()
    age = GaugeMetricFamily("lvmcal_jobs_oldest_queued_age_seconds",
                            "Age of the oldest queued job, seconds (0 when none waits).")
    age.add_metric([], max(0.0, (now - oldest).total_seconds()) if oldest else 0.0)

    backlog = GaugeMetricFamily(
        "lvmcal_reports_backlog",
        "Jobs whose HTML / PDF documents are still to render (report pending or rendering).")
    backlog.add_metric([], conn.execute(
        select(func.count()).select_from(t)
        .where(t.c.report_status.in_(REPORT_BACKLOG_STATES))).scalar_one())

    recent: dict[tuple[str, str], list[float]] = defaultdict(list)
    for kind, status, d in conn.execute(
            select(t.c.kind, t.c.status, t.c.duration_s)
            .where(t.c.finished_at >= now - timedelta(seconds=window_s),
                   t.c.duration_s.is_not(None))
            .order_by(t.c.finished_at.desc()).limit(DURATION_WINDOW_ROWS)):
        recent[(kind, status)].append(float(d))
    durations = SummaryMetricFamily(
        "lvmcal_job_duration_seconds",
        f"Run time of finished jobs, seconds: count and sum over all finished jobs, "
        f"quantiles over those finished in the last {window_s:g} s.",
        labels=["kind", "status"])
    for (kind, status), (n, total) in sorted(totals.items()):
        durations.add_metric([kind, status], n, total)
        values = sorted(recent.get((kind, status), ()))
        for q in QUANTILES:
            durations.add_sample(durations.name,
                                 {"kind": kind, "status": status, "quantile": f"{q:g}"},
                                 quantile(values, q))
    return [jobs, age, backlog, durations]


def webhook_families(conn: Connection, deliveries: Table,
                     attempts: Table | None) -> list[Metric]:
    """Deliveries per state (every state of the model present, 0 when none) and failed
    attempts (cumulative: attempts are kept)."""
    from service.db import webhook_models

    counts = dict.fromkeys(getattr(webhook_models, "DELIVERY_STATUSES", ()), 0)
    for state, n in conn.execute(select(deliveries.c.status, func.count())
                                 .group_by(deliveries.c.status)):
        counts[state] = n
    states = GaugeMetricFamily("lvmcal_webhook_deliveries",
                               "Webhook deliveries per state (pending = waiting to be sent).",
                               labels=["state"])
    for state, n in counts.items():
        states.add_metric([str(state)], n)
    out: list[Metric] = [states]
    if attempts is not None:
        failures = CounterMetricFamily(
            "lvmcal_webhook_failures",
            "Failed webhook delivery attempts (non-2xx answer, connection error, timeout).")
        failures.add_metric([], conn.execute(
            select(func.count()).select_from(attempts)
            .where(attempts.c.outcome == WEBHOOK_FAILED_OUTCOME)).scalar_one())
        out.append(failures)
    return out


class DatabaseCollector:
    """A Prometheus collector reading :func:`job_families` and :func:`webhook_families` at
    scrape time. ``connect``: a callable returning a connection context (default: the
    service's engine); ``metadata``: where to look for the webhook table (default: the
    service's models)."""

    def __init__(self, connect: Callable | None = None, metadata: MetaData | None = None,
                 window_s: float = DURATION_WINDOW_S):
        self._connect, self._metadata, self.window_s = connect, metadata, window_s

    def describe(self) -> list[Metric]:
        return []  # nothing to check at registration; no query before the first scrape

    def _connection(self):
        if self._connect is not None:
            return self._connect()
        from service.db.engine import get_engine

        return get_engine().connect()

    def sources(self) -> dict[str, Callable[[Connection], list[Metric]]]:
        """The queries of this scrape by source name; "webhooks" only when the models
        define the deliveries table."""
        metadata = self._metadata
        if metadata is None:
            from service.db.base import Base

            metadata = Base.metadata
        out = {"jobs": lambda c: job_families(c, window_s=self.window_s)}
        deliveries = metadata.tables.get(WEBHOOK_DELIVERIES_TABLE)
        if deliveries is not None:
            attempts = metadata.tables.get(WEBHOOK_ATTEMPTS_TABLE)
            out["webhooks"] = lambda c: webhook_families(c, deliveries, attempts)
        return out

    def collect(self) -> Iterator[Metric]:
        up = GaugeMetricFamily("lvmcal_metrics_source_up",
                               "1 if the source's database queries succeeded at this scrape.",
                               labels=["source"])
        for name, source in self.sources().items():
            try:
                with self._connection() as conn:
                    families = source(conn)
            except Exception:
                log.warning("metrics source %s failed; its metrics are left out of this "
                            "scrape", name, exc_info=True)
                up.add_metric([name], 0)
                continue
            up.add_metric([name], 1)
            yield from families
        yield up
