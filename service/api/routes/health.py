"""Liveness (the process answers) and readiness (the service can do its work now).

Readiness (``GET /v1/health/ready``: 200 ready, 503 not ready, every check named in
``checks`` and the failing ones in ``failed``) is polled, so it stays cheap: one short
transaction, a file created and removed, one ``statvfs`` and, distributed, a broker ping.

* ``database``: reachable, migrated and writable. PostgreSQL: not a standby in recovery
  (``pg_is_in_recovery()``) and ``transaction_read_only`` off; SQLite: the write lock can be
  taken (every transaction begins IMMEDIATE), waiting at most ``LVMCAL_READY_LOCK_TIMEOUT_S``.
* ``data_dir`` (SQLite): the data directory and the database's directory take a new file.
* ``disk_space`` (SQLite): at least ``LVMCAL_READY_MIN_FREE_BYTES`` free there.
* ``job_runners``: a job runner (role jobs or all; embedded runner or Celery worker) beat
  within ``stale_after_s`` (the ``runners`` table, :mod:`workers.heartbeat`).
* ``broker`` (distributed): Redis answers a ping.
"""

from __future__ import annotations

import os
import shutil
import uuid
from datetime import timedelta
from functools import lru_cache
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy import func, select, text
from sqlalchemy.engine import make_url

from service.db.engine import get_engine
from service.db.models import Runner, utcnow
from service.settings import Settings, get_settings

router = APIRouter(prefix="/health", tags=["health"])

OK = "ok"
EMBEDDED_BROKER = "embedded (database queue)"


class ReadinessSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LVMCAL_READY_", extra="ignore")

    min_free_bytes: int = Field(64 * 1024 * 1024, ge=0, description="Readiness fails when "
                                "less disk space than this is free in the data directory.")
    lock_timeout_s: float = Field(5.0, gt=0, description="Longest wait of readiness for "
                                  "SQLite's write lock, seconds.")


@lru_cache
def readiness_settings() -> ReadinessSettings:
    """The readiness settings (cached; tests clear the cache to change them)."""
    return ReadinessSettings()


@router.get("/live", summary="Liveness")
def live() -> dict:
    return {"status": "ok"}


def _error(exc: BaseException) -> str:
    msg = " ".join(str(exc).split())[:160]
    return f"error: {type(exc).__name__}" + (f": {msg}" if msg else "")


def _sqlite_path(settings: Settings) -> Path | None:
    url = make_url(settings.sqlalchemy_url)
    if url.get_backend_name() != "sqlite" or url.database in (None, "", ":memory:"):
        return None
    return Path(url.database)


def _database_writable(conn) -> str:
    """PostgreSQL: a primary accepting writes. (SQLite: the BEGIN IMMEDIATE that opened
    this transaction took the write lock, or it raised.)"""
    if conn.dialect.name != "postgresql":
        return OK
    recovery, read_only = conn.execute(text(
        "SELECT pg_is_in_recovery(), current_setting('transaction_read_only')")).one()
    if recovery:
        return "error: read-only (a standby in recovery)"
    if read_only == "on":
        return "error: read-only (transaction_read_only is on)"
    return OK


def _job_runners(conn, settings: Settings) -> str:
    cutoff = utcnow() - timedelta(seconds=settings.stale_after_s)
    fresh, last = conn.execute(
        select(func.count().filter(Runner.heartbeat_at >= cutoff), func.max(Runner.heartbeat_at))
        .where(Runner.role.in_(("jobs", "all")), Runner.stopped_at.is_(None))).one()
    if fresh:
        return OK
    if last is None:
        return "error: no job runner has a heartbeat"
    age = (utcnow() - last).total_seconds()
    return (f"error: no job runner heartbeat within {settings.stale_after_s:g} s (the last "
            f"one {age:.1f} s ago)")


def _database_checks(settings: Settings, lock_timeout_s: float) -> dict[str, str]:
    checks: dict[str, str] = {}
    try:
        with get_engine().connect() as conn:
            sqlite = conn.dialect.name == "sqlite"
            if sqlite:  # wait for the write lock briefly, not the runners' 30 s
                conn.connection.dbapi_connection.execute(
                    f"PRAGMA busy_timeout={int(lock_timeout_s * 1000)}")
            try:
                with conn.begin():  # SQLite: BEGIN IMMEDIATE (service.db.engine)
                    conn.execute(text("SELECT 1 FROM alembic_version"))
                    checks["database"] = _database_writable(conn)
                    checks["job_runners"] = _job_runners(conn, settings)
            finally:
                if sqlite:
                    conn.connection.dbapi_connection.execute("PRAGMA busy_timeout=30000")
    except Exception as exc:
        checks["database"] = _error(exc)
        checks.setdefault("job_runners", "error: unknown (the database cannot be read)")
    return checks


def _directories(settings: Settings) -> list[Path]:
    db = _sqlite_path(settings)
    dirs = [settings.data_dir.resolve()]
    if db is not None and db.resolve().parent not in dirs:
        dirs.append(db.resolve().parent)
    return dirs


def _probe_write(directory: Path) -> str:
    probe = directory / f".ready-{uuid.uuid4().hex}"
    try:
        fd = os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
        try:
            os.write(fd, b"ok")
        finally:
            os.close(fd)
        probe.unlink()
    except OSError as exc:
        return f"error: {directory} is not writable ({exc.strerror or type(exc).__name__})"
    return OK


def _disk_space(directory: Path, floor: int) -> str:
    try:
        free = shutil.disk_usage(directory).free
    except OSError as exc:
        return f"error: {directory}: {exc.strerror or type(exc).__name__}"
    if free < floor:
        return f"error: {free} bytes free in {directory}, below the floor of {floor}"
    return OK


def _file_checks(settings: Settings, floor: int) -> dict[str, str]:
    """The data directory, where SQLite writes the database, its WAL and its journal."""
    if _sqlite_path(settings) is None:
        return {}
    dirs = _directories(settings)
    writable = [r for r in map(_probe_write, dirs) if r != OK]
    space = [r for r in (_disk_space(d, floor) for d in dirs if d.is_dir()) if r != OK]
    return {"data_dir": writable[0] if writable else OK,
            "disk_space": space[0] if space else OK}


def _broker(settings: Settings) -> str:
    if not settings.distributed:
        return EMBEDDED_BROKER
    try:
        import redis

        redis.Redis.from_url(settings.broker_url, socket_timeout=2).ping()
        return OK
    except Exception as exc:
        return f"error: {type(exc).__name__}"


def readiness() -> tuple[bool, dict]:
    """(ready, the answer's body)."""
    settings, rs = get_settings(), readiness_settings()
    checks = _database_checks(settings, rs.lock_timeout_s)
    checks.update(_file_checks(settings, rs.min_free_bytes))
    checks["broker"] = _broker(settings)
    failed = sorted(k for k, v in checks.items() if v not in (OK, EMBEDDED_BROKER))
    return not failed, {"status": "not ready" if failed else "ready", "checks": checks,
                        "failed": failed}


# the summary is in the published OpenAPI document (schemas/published): kept as it was
@router.get("/ready", summary="Readiness: database and broker reachable")
def ready() -> JSONResponse:
    ok, body = readiness()
    return JSONResponse(body, status_code=200 if ok else 503)
