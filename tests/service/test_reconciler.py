"""The reconciler re-sends a job at most once per window, whatever the backlog (issue 13:
a 200-job backlog used to be re-sent every few seconds, 4,532 sends in a run).

The broker is faked (a recorder in place of :func:`service.dispatch._publisher`, the Redis
``run_id`` from a variable): these tests count sends, on SQLite and PostgreSQL alike.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from datetime import timedelta

import pytest
from sqlalchemy import func, select, update

from service import dispatch
from service.db.engine import reset_engine, unit_of_work
from service.db.models import Job, MeasurementSession, Network, utcnow
from service.settings import get_settings

BACKLOG = 200


class FakeBroker:
    """Records ``send_task`` calls; ``down`` makes them fail like a closed port."""

    def __init__(self) -> None:
        self.sent: Counter[str] = Counter()
        self.calls: list[dict] = []
        self.down = False
        self.run_id = "run-1"

    def send_task(self, name, args=None, **options):
        self.calls.append({"name": name, "args": args, **options})
        if self.down:
            raise OSError("Connection refused")
        if name == dispatch.TASK_NAME:
            self.sent[args[0]] += 1


@pytest.fixture
def broker(env, monkeypatch) -> FakeBroker:
    fake = FakeBroker()
    monkeypatch.setenv("LVMCAL_BROKER_URL", "redis://127.0.0.1:1/0")  # distributed, faked
    get_settings.cache_clear()
    reset_engine()
    monkeypatch.setattr(dispatch, "_publisher", lambda: fake)
    monkeypatch.setattr(dispatch, "broker_run_id", lambda: fake.run_id)
    monkeypatch.setattr("service.webhooks.dispatch.reconcile", lambda: None)
    yield fake
    get_settings.cache_clear()


def _backlog(n: int) -> list[str]:
    """``n`` queued jobs, never published, as uploads leave them when the broker is down."""
    ids = []
    with unit_of_work() as db:
        db.add(Network(id="cell-r", name="Reconciler", kind="multilateration", created_by="test"))
        db.flush()
        for i in range(n):
            raw = f"session {i}".encode()
            s = MeasurementSession(network_id="cell-r", kind="multilateration.selfcal", raw=raw,
                                   content_type="application/json",
                                   sha256=hashlib.sha256(raw).hexdigest(), size_bytes=len(raw),
                                   uploaded_by="test")
            db.add(s)
            db.flush()
            j = Job(network_id="cell-r", session_id=s.id, kind="multilateration.selfcal",
                    created_by="test", queued_at=utcnow() - timedelta(minutes=1))
            db.add(j)
            db.flush()
            ids.append(j.id)
    return ids


def _unpublished() -> int:
    with unit_of_work() as db:
        return db.scalar(select(func.count()).select_from(Job).where(
            Job.status == "queued", Job.published_at.is_(None)))


def test_a_backlog_is_sent_once_not_once_per_pass(broker):
    ids = _backlog(BACKLOG)
    state = dispatch.ReconcilerState()
    per_pass = [dispatch.reconcile_once(state) for _ in range(8)]
    assert sum(per_pass) == BACKLOG == state.sent_total, per_pass
    assert set(broker.sent) == set(ids) and set(broker.sent.values()) == {1}
    assert _unpublished() == 0
    # every send bounded: no retries inside a pass
    assert all(c["retry"] is False for c in broker.calls)


def test_a_broker_restart_resends_each_queued_job_once_more(broker):
    ids = _backlog(BACKLOG)
    state = dispatch.ReconcilerState()
    for _ in range(4):
        dispatch.reconcile_once(state)
    assert sum(broker.sent.values()) == BACKLOG
    broker.run_id = "run-2"  # Redis restarted: its messages may be lost
    after_restart = [dispatch.reconcile_once(state) for _ in range(6)]
    assert sum(after_restart) == BACKLOG, after_restart
    assert {broker.sent[j] for j in ids} == {2}
    # the same run_id again: nothing more
    assert sum(dispatch.reconcile_once(state) for _ in range(3)) == 0


def test_the_broker_down_during_the_restart_resend_resends_when_it_is_back(broker):
    ids = _backlog(20)
    state = dispatch.ReconcilerState()
    dispatch.reconcile_once(state)
    broker.run_id, broker.down = "run-2", True
    assert dispatch.reconcile_once(state) == 0  # the first failed send ends the pass
    assert len(broker.calls) == 21  # 20 sends, then one attempt
    broker.down = False
    assert dispatch.reconcile_once(state) == 20
    assert {broker.sent[j] for j in ids} == {2}
    assert dispatch.reconcile_once(state) == 0


def test_jobs_sent_within_the_visibility_window_wait_for_it(broker, monkeypatch):
    ids = _backlog(5)
    state = dispatch.ReconcilerState()
    assert dispatch.reconcile_once(state) == 5
    from workers.celery_app import visibility_timeout_s

    assert dispatch.republish_window_s() == visibility_timeout_s() >= 1500
    with unit_of_work() as db:  # sent longer ago than the window: lost, send again
        db.execute(update(Job).where(Job.id == ids[0]).values(
            published_at=utcnow() - timedelta(seconds=visibility_timeout_s() + 1)))
        db.execute(update(Job).where(Job.id == ids[1]).values(
            published_at=utcnow() - timedelta(seconds=visibility_timeout_s() - 60)))
    assert dispatch.reconcile_once(state) == 1 and broker.sent[ids[0]] == 2
    monkeypatch.setenv("LVMCAL_REPUBLISH_AFTER_S", "30")  # the window is a setting
    get_settings.cache_clear()
    assert dispatch.republish_window_s() == 30
    assert dispatch.reconcile_once(state) == 1 and broker.sent[ids[1]] == 2


def test_a_stale_running_job_is_resent_once_per_stale_window(broker):
    (job_id,) = _backlog(1)
    state = dispatch.ReconcilerState()
    assert dispatch.reconcile_once(state) == 1
    stale = get_settings().stale_after_s
    long_ago = utcnow() - timedelta(seconds=10 * stale)
    with unit_of_work() as db:  # claimed, then its worker went silent
        db.execute(update(Job).where(Job.id == job_id).values(
            status="running", attempts=1, worker="dead", heartbeat_at=long_ago,
            published_at=long_ago))
    assert [dispatch.reconcile_once(state) for _ in range(5)] == [1, 0, 0, 0, 0]
    assert broker.sent[job_id] == 2
    with unit_of_work() as db:  # a stale window later, still silent: once more
        db.execute(update(Job).where(Job.id == job_id).values(
            published_at=utcnow() - timedelta(seconds=stale + 1)))
    assert [dispatch.reconcile_once(state) for _ in range(3)] == [1, 0, 0]
    assert broker.sent[job_id] == 3
    with unit_of_work() as db:  # a live heartbeat: never re-sent
        db.execute(update(Job).where(Job.id == job_id).values(
            heartbeat_at=utcnow(), published_at=long_ago))
    assert dispatch.reconcile_once(state) == 0


def test_an_unreadable_run_id_is_not_a_restart(broker):
    _backlog(3)
    state = dispatch.ReconcilerState()
    dispatch.reconcile_once(state)
    broker.run_id = None  # INFO failed: undecided
    assert dispatch.reconcile_once(state) == 0
    broker.run_id = "run-1"  # the same broker answered again
    assert dispatch.reconcile_once(state) == 0
