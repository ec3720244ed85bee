"""Readiness tells the truth: each failing dependency is named, and it recovers when fixed."""

from __future__ import annotations

import os
import uuid
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, delete, event, insert, text

from service.api.routes.health import readiness_settings
from service.db.engine import get_engine, reset_engine
from service.db.models import Runner, utcnow
from service.settings import get_settings
from tests.conftest import PG_URL, alembic_upgrade
from workers.heartbeat import RunnerHeartbeat


@pytest.fixture
def api(env):
    with get_engine().begin() as c:  # rows of earlier tests (PostgreSQL: one database)
        c.execute(delete(Runner))
    from service.api.app import create_app

    with TestClient(create_app(reconciler=False)) as c:
        yield c
    readiness_settings.cache_clear()


def _ready(c) -> tuple[int, dict]:
    r = c.get("/v1/health/ready")
    return r.status_code, r.json()


def _beat(role="jobs", age_s: float = 0.0, name: str | None = None) -> str:
    name = name or f"embedded:test:{uuid.uuid4().hex[:6]}"
    at = utcnow() - timedelta(seconds=age_s)
    with get_engine().begin() as c:
        c.execute(insert(Runner).values(id=name, kind="embedded", role=role, host="test",
                                        pid=1, started_at=at, heartbeat_at=at))
    return name


def test_not_ready_without_a_runner_then_ready_with_a_fresh_beat(api):
    code, body = _ready(api)
    assert code == 503 and body["failed"] == ["job_runners"], body
    assert body["checks"]["job_runners"] == "error: no job runner has a heartbeat"
    assert body["checks"]["database"] == "ok"
    _beat(role="reports")  # a report runner does not run jobs
    assert _ready(api)[1]["failed"] == ["job_runners"]
    _beat(role="jobs")
    code, body = _ready(api)
    assert code == 200 and body["status"] == "ready" and body["failed"] == [], body
    assert set(body["checks"]) >= {"database", "job_runners", "broker"}
    assert api.get("/v1/health/live").json() == {"status": "ok"}


def test_a_stale_beat_is_not_a_runner(api):
    stale = get_settings().stale_after_s
    _beat(role="all", age_s=stale + 5)
    code, body = _ready(api)
    assert code == 503 and body["failed"] == ["job_runners"]
    assert body["checks"]["job_runners"].startswith(
        f"error: no job runner heartbeat within {stale:g} s")


def test_the_heartbeat_thread_beats_registers_and_deregisters(api):
    beat = RunnerHeartbeat("embedded", "jobs").start()
    try:
        assert _ready(api)[0] == 200
        first = beat.beats
        from tests.integration.conftest import wait_for

        wait_for(lambda: beat.beats > first + 1, 30, "two more beats from the thread")
    finally:
        beat.stop()
    code, body = _ready(api)
    assert code == 503 and body["failed"] == ["job_runners"]
    with get_engine().connect() as c:
        assert c.execute(text("SELECT count(*) FROM runners")).scalar() == 0


def test_a_busy_runner_keeps_beating_and_a_hung_loop_stops(env):
    beat = RunnerHeartbeat("embedded", "jobs")
    silent = get_settings().stale_after_s + 1
    assert beat.loop_alive()
    beat._tick -= silent  # the loop did not move for stale_after_s, outside any work
    assert not beat.loop_alive()
    beat.tick()
    assert beat.loop_alive()
    with beat.busy():
        beat._tick -= silent  # inside a job: bounded by the job's time limit
        assert beat.loop_alive()
        beat._tick -= get_settings().job_time_limit_s
        assert not beat.loop_alive()


@pytest.mark.skipif(bool(PG_URL), reason="the data directory is SQLite's")
def test_not_ready_when_the_data_directory_is_not_writable(api, env, tmp_path, monkeypatch):
    _beat()
    assert _ready(api)[0] == 200
    data = tmp_path / "data"
    if os.geteuid() != 0:
        data.chmod(0o555)
        undo = lambda: data.chmod(0o755)  # noqa: E731
    else:  # root writes through a mode: a data directory whose parent is a file
        blocker = tmp_path / "a-file"
        blocker.write_text("not a directory")
        db = get_settings().sqlalchemy_url
        monkeypatch.setenv("LVMCAL_DATABASE_URL", db)  # the database stays where it is
        monkeypatch.setenv("LVMCAL_DATA_DIR", str(blocker / "data"))
        get_settings.cache_clear()
        undo = lambda: (monkeypatch.setenv("LVMCAL_DATA_DIR", str(data)),  # noqa: E731
                        get_settings.cache_clear())
    try:
        code, body = _ready(api)
        assert code == 503 and body["failed"] == ["data_dir"], body
        assert "is not writable" in body["checks"]["data_dir"]
    finally:
        undo()
    assert _ready(api)[0] == 200
    assert not list(data.glob(".ready-*"))  # the probe cleans up


@pytest.mark.skipif(bool(PG_URL), reason="the data directory is SQLite's")
def test_not_ready_below_the_free_disk_floor(api, monkeypatch):
    _beat()
    monkeypatch.setenv("LVMCAL_READY_MIN_FREE_BYTES", str(2**62))
    readiness_settings.cache_clear()
    code, body = _ready(api)
    assert code == 503 and body["failed"] == ["disk_space"], body
    assert "below the floor" in body["checks"]["disk_space"]
    monkeypatch.delenv("LVMCAL_READY_MIN_FREE_BYTES")
    readiness_settings.cache_clear()
    assert _ready(api)[0] == 200


@pytest.mark.skipif(bool(PG_URL), reason="SQLite's read-only mode")
def test_not_ready_when_sqlite_is_read_only(api):
    _beat()
    engine = get_engine()

    def query_only(dbapi_conn, _record):
        dbapi_conn.execute("PRAGMA query_only=ON")  # what a read-only database looks like

    event.listen(engine, "connect", query_only)
    engine.dispose()
    try:
        code, body = _ready(api)
        assert code == 503 and body["failed"] == ["database", "job_runners"], body
        assert "readonly" in body["checks"]["database"], body
    finally:
        event.remove(engine, "connect", query_only)
        engine.dispose()
    assert _ready(api)[0] == 200


@pytest.mark.skipif(not PG_URL, reason="needs PostgreSQL (LVMCAL_TEST_DATABASE_URL)")
def test_not_ready_when_postgresql_is_read_only(env, monkeypatch):
    name = f"lvmcal_ro_{uuid.uuid4().hex[:8]}"
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = PG_URL.rsplit("/", 1)[0] + "/" + name
    try:
        alembic_upgrade(url)
        monkeypatch.setenv("LVMCAL_DATABASE_URL", url)
        get_settings.cache_clear()
        reset_engine()
        _beat()
        from service.api.app import create_app

        with TestClient(create_app(reconciler=False)) as c:
            assert _ready(c)[0] == 200
            with admin.connect() as a:
                a.execute(text(f'ALTER DATABASE "{name}" SET default_transaction_read_only = on'))
            reset_engine()  # new sessions read the database's setting
            code, body = _ready(c)
            assert code == 503 and body["failed"] == ["database"], body
            assert body["checks"]["database"] == \
                "error: read-only (transaction_read_only is on)"
            with admin.connect() as a:
                a.execute(text(f'ALTER DATABASE "{name}" RESET default_transaction_read_only'))
            reset_engine()
            assert _ready(c)[0] == 200
    finally:
        reset_engine()
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()
