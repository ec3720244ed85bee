"""Test fixtures: every test gets a database built by ``alembic upgrade head``.

Default: a fresh SQLite file per test. With ``LVMCAL_TEST_DATABASE_URL`` (PostgreSQL, set by
``.ci/run``) one database per run, emptied between tests. ``LVMCAL_TEST_BROKER_URL``
(Redis) switches the end-to-end tests to real Celery workers.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from service.db.engine import reset_engine
from service.settings import get_settings

ROOT = Path(__file__).resolve().parent.parent
PG_URL = os.environ.get("LVMCAL_TEST_DATABASE_URL")
BROKER_URL = os.environ.get("LVMCAL_TEST_BROKER_URL")
_TABLES = ("artifacts", "results", "jobs", "calibration_versions", "sessions", "audit_events",
           "networks", "api_keys", "webhook_attempts", "webhook_deliveries",
           "webhook_subscriptions", "runners", "console_sessions")


def alembic_upgrade(url: str) -> None:
    from alembic import command
    from alembic.config import Config

    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.attributes["url"] = url
    cfg.attributes["skip_logging"] = True
    command.upgrade(cfg, "head")


@pytest.fixture(scope="session")
def pg_database():
    """A fresh PostgreSQL database for this run (dropped at the end)."""
    if not PG_URL:
        yield None
        return
    name = f"lvmcal_test_{uuid.uuid4().hex[:8]}"
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = PG_URL.rsplit("/", 1)[0] + "/" + name
    alembic_upgrade(url)
    yield url
    reset_engine()
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture
def env(tmp_path, monkeypatch, pg_database) -> dict[str, str]:
    """Settings for a clean database; returned as the environment a subprocess needs."""
    values = {"LVMCAL_DATA_DIR": str(tmp_path / "data"), "LVMCAL_HEARTBEAT_S": "0.5",
              "LVMCAL_STALE_AFTER_S": "3", "LVMCAL_RECONCILE_EVERY_S": "0.5",
              "LVMCAL_REQUEUE_AFTER_S": "5", "LVMCAL_POLL_INTERVAL_S": "0.1"}
    if pg_database:
        values["LVMCAL_DATABASE_URL"] = pg_database
        eng = create_engine(pg_database)
        with eng.begin() as c:  # around the guards of migration 0008 (superuser, tests only)
            c.execute(text("SET LOCAL session_replication_role = replica"))
            c.execute(text("TRUNCATE " + ", ".join(_TABLES) + " CASCADE"))
            c.execute(text("UPDATE audit_head SET seq = 0, hash = :g"), {"g": "0" * 64})
        eng.dispose()
    for k, v in values.items():
        monkeypatch.setenv(k, v)
    monkeypatch.delenv("LVMCAL_BROKER_URL", raising=False)
    get_settings.cache_clear()
    reset_engine()
    if not pg_database:
        alembic_upgrade(get_settings().sqlalchemy_url)
    yield values
    reset_engine()
    get_settings.cache_clear()


@pytest.fixture
def client(env):
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    with TestClient(create_app()) as c:
        yield c


@pytest.fixture
def network(client) -> str:
    r = client.post("/v1/networks", json={"id": "cell-1", "name": "Cell 1",
                                          "kind": "multilateration"})
    assert r.status_code == 201, r.text
    return "cell-1"
