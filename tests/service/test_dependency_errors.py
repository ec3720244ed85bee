"""Dependency faults never answer 500 (issue 13).

* the database unreachable, read-only or full: 503 problem with ``Retry-After``, and
  nothing stored (a request is one transaction);
* a ``DataError`` / ``IntegrityError`` caused by the input: 422 / 409 problem;
* any unexpected exception: a 500 ``internal`` problem naming the request id, logged once
  with its stack, and the keep-alive connection kept (a real uvicorn server);
* the broker unreachable: uploads commit and answer 202 at once (one bounded send, no
  retries), their jobs left unpublished for the reconciler.

SQLite by default, PostgreSQL with LVMCAL_TEST_DATABASE_URL.
"""

from __future__ import annotations

import re
import sqlite3
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, event, func, select, text
from sqlalchemy import exc as sa_exc
from sqlalchemy.orm import Session

from service.api.app import create_app
from service.api.problems import classify_database_error
from service.db.engine import get_engine, reset_engine
from service.db.models import AuditEvent, Job, MeasurementSession, Network
from service.settings import get_settings
from tests.integration.conftest import free_port
from tests.service.test_observability import LogCapture, json_logs  # noqa: F401 (fixture)
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _body(network: str, seed: int = 1, m: int = 12) -> dict:
    rng = np.random.default_rng(seed)
    st, home, tg = selfcal_truth(rng, m=m)
    return selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001)


def _counts(url: str) -> dict[str, int]:
    """Rows per table, read on a fresh engine (not the app's)."""
    eng = create_engine(url)
    try:
        with eng.connect() as c:
            return {m.__tablename__: c.scalar(select(func.count()).select_from(m))
                    for m in (Network, MeasurementSession, Job, AuditEvent)}
    finally:
        eng.dispose()


def _assert_503(r: httpx.Response, reason: str) -> None:
    assert r.status_code == 503, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert int(r.headers["retry-after"]) > 0
    body = r.json()
    assert body["type"].endswith("/" + reason) and body["status"] == 503, body


def _on_connect(sql_sqlite: str, sql_pg: str) -> None:
    """Run one statement on every new connection of the app's (fresh) engine."""
    reset_engine()
    eng = get_engine()
    sql = sql_sqlite if eng.dialect.name == "sqlite" else sql_pg

    @event.listens_for(eng, "connect")
    def _apply(dbapi_conn, _record):
        cur = dbapi_conn.cursor()
        cur.execute(sql)
        cur.close()


# -- the database read-only, full, gone --------------------------------------------------


def test_a_read_only_database_answers_503_and_stores_nothing(client, network):
    url = get_settings().sqlalchemy_url
    before = _counts(url)
    # SQLite: query_only (as a read-only file); PostgreSQL: a read-only transaction, as on
    # a standby (SQLSTATE 25006 from the server itself)
    _on_connect("PRAGMA query_only = ON", "SET default_transaction_read_only = on")
    _assert_503(client.post("/v1/sessions", json=_body(network)), "database_read_only")
    _assert_503(client.post("/v1/networks", json={"id": "n2", "name": "N2",
                                                  "kind": "multilateration"}),
                "database_read_only")
    if get_engine().dialect.name == "postgresql":  # (SQLite: every transaction BEGINs
        assert client.get(f"/v1/networks/{network}").status_code == 200  # IMMEDIATE)
    assert _counts(url) == before
    reset_engine()  # writable again: the same upload is accepted, no restart
    assert client.post("/v1/sessions", json=_body(network)).status_code == 202


def test_a_full_sqlite_database_answers_503_storage_full(client, network):
    if get_engine().dialect.name != "sqlite":
        pytest.skip("max_page_count is SQLite's; PostgreSQL's 53100 is classified below")
    url = get_settings().sqlalchemy_url
    raw = sqlite3.connect(get_engine().url.database)  # no free pages left, then no new one
    raw.execute("VACUUM")
    pages = raw.execute("PRAGMA page_count").fetchone()[0]
    raw.close()
    before = _counts(url)
    _on_connect(f"PRAGMA max_page_count = {pages}", "")
    # a session larger than the room left in partly filled pages
    _assert_503(client.post("/v1/sessions", json=_body(network, m=300)), "storage_full")
    assert _counts(url) == before


def test_a_stopped_database_server_answers_503(env, monkeypatch):
    # nothing listens on this port: connection refused, as while PostgreSQL is stopped
    monkeypatch.setenv("LVMCAL_DATABASE_URL",
                       f"postgresql+psycopg://postgres@127.0.0.1:{free_port()}/lvmcal")
    get_settings.cache_clear()
    reset_engine()
    with TestClient(create_app(reconciler=False)) as client:
        _assert_503(client.get("/v1/networks"), "database_unavailable")
        _assert_503(client.post("/v1/sessions", json=_body("cell-1")), "database_unavailable")
        _assert_503(client.get("/v1/jobs/nope"), "database_unavailable")


def test_a_fault_inside_the_upload_transaction_rolls_all_of_it_back(client, network,
                                                                    monkeypatch):
    """The session and job rows are written, then the database fails before the commit:
    503, and neither row (nor their audit events) is left."""
    from service.usecases import sessions as sessions_uc

    real = sessions_uc.submit_session

    def submit_then_fail(db, *args, **kwargs):
        real(db, *args, **kwargs)
        db.flush()
        assert db.scalar(select(func.count()).select_from(Job)) >= 1  # written, uncommitted
        raise sa_exc.OperationalError("INSERT ...", {}, sqlite3.OperationalError(
            "disk I/O error"))

    url = get_settings().sqlalchemy_url
    before = _counts(url)
    monkeypatch.setattr(sessions_uc, "submit_session", submit_then_fail)
    _assert_503(client.post("/v1/sessions", json=_body(network)), "database_unavailable")
    assert _counts(url) == before


def test_a_failed_commit_answers_503(client, monkeypatch):
    url = get_settings().sqlalchemy_url
    before = _counts(url)

    def boom(self):
        raise sa_exc.OperationalError("COMMIT", {}, sqlite3.OperationalError("disk I/O error"))

    monkeypatch.setattr(Session, "commit", boom)
    _assert_503(client.post("/v1/networks", json={"id": "n3", "name": "N3",
                                                  "kind": "multilateration"}),
                "database_unavailable")
    monkeypatch.undo()
    assert _counts(url) == before


def test_a_value_the_database_cannot_store_is_422_not_500(client):
    r = client.post("/v1/networks", json={"id": "n4", "name": "with \u0000 NUL",
                                          "kind": "multilateration"})
    # refused by validation (control_character) before any database sees it; a value that
    # only the database refuses (DataError) is 422 invalid_value (classification below)
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["reason"] == "control_character", r.text
    assert client.get("/v1/networks/n4").status_code == 404  # nothing stored


class _PgError(Exception):
    def __init__(self, sqlstate: str):
        super().__init__(f"sqlstate {sqlstate}")
        self.sqlstate = sqlstate


@pytest.mark.parametrize(("error", "expected"), [
    (sa_exc.InternalError("UPDATE", {}, _PgError("25006")), (503, "database_read_only")),
    (sa_exc.OperationalError("INSERT", {}, _PgError("53100")), (503, "storage_full")),
    (sa_exc.OperationalError("SELECT", {}, _PgError("57P01")), (503, "database_unavailable")),
    (sa_exc.OperationalError("SELECT", {}, _PgError("08006")), (503, "database_unavailable")),
    (sa_exc.OperationalError("SELECT", {}, _PgError("53300")), (503, "database_unavailable")),
    (sa_exc.InterfaceError("SELECT", {}, Exception("connection closed")),
     (503, "database_unavailable")),
    (sa_exc.DBAPIError("SELECT", {}, Exception("gone"), connection_invalidated=True),
     (503, "database_unavailable")),
    (sa_exc.TimeoutError("QueuePool limit reached"), (503, "database_unavailable")),
    (sa_exc.DisconnectionError("gone"), (503, "database_unavailable")),
    (sa_exc.OperationalError("INSERT", {}, sqlite3.OperationalError(
        "attempt to write a readonly database")), (503, "database_read_only")),
    (sa_exc.OperationalError("INSERT", {}, sqlite3.OperationalError(
        "database or disk is full")), (503, "storage_full")),
    (sa_exc.OperationalError("INSERT", {}, sqlite3.OperationalError("database is locked")),
     (503, "database_unavailable")),
    (sa_exc.IntegrityError("INSERT", {}, _PgError("23505")), (409, "conflict")),
    (sa_exc.DataError("INSERT", {}, _PgError("22021")), (422, "invalid_value")),
    (sa_exc.ProgrammingError("SELECT", {}, _PgError("42P01")), None),  # a bug: 500
    (ValueError("not a database error"), None),
])
def test_database_errors_are_classified(error, expected):
    assert classify_database_error(error) == expected


# -- unexpected exceptions: a problem, logged, the connection kept ----------------------


class _Connections:
    """ASGI wrapper recording each request's client address (host, port): the same port is
    the same TCP connection."""

    def __init__(self, app):
        self.app, self.clients = app, []

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http":
            self.clients.append(tuple(scope["client"]))
        await self.app(scope, receive, send)


@contextmanager
def _serve(app) -> Iterator[str]:
    """``app`` on a real uvicorn server (loopback, free port) in a thread."""
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None,
                                           lifespan="on", timeout_keep_alive=60))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        for _ in range(600):
            if server.started:
                break
            thread.join(0.1)
        assert server.started, "uvicorn did not start"
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(30)


def test_an_unexpected_exception_is_a_problem_and_keeps_the_connection(env, json_logs):  # noqa: F811
    app = create_app(reconciler=False)

    def explode() -> dict:
        raise RuntimeError("a bug in a handler")

    app.add_api_route("/v1/test-explode", explode)
    wrapped = _Connections(app)
    with _serve(wrapped) as base, httpx.Client(base_url=base, timeout=30) as http:
        r = http.get("/v1/test-explode", headers={"X-Request-ID": "req-boom-1"})
        assert r.status_code == 500
        assert r.headers["content-type"].startswith("application/problem+json")
        body = r.json()
        assert body["type"].endswith("/internal") and body["status"] == 500
        assert body["request_id"] == "req-boom-1" == r.headers["x-request-id"]
        assert "RuntimeError" not in r.text  # no stack to the client
        assert r.headers.get("connection", "").lower() != "close"
        r2 = http.get("/v1/health/live")  # the same connection, after the 500
        assert r2.status_code == 200
        metrics = http.get("/metrics").text
    assert len(wrapped.clients) == 3 and len(set(wrapped.clients)) == 1, wrapped.clients
    assert re.search(r'lvmcal_http_requests_total\{method="GET",route="/v1/test-explode",'
                     r'status="500"\} 1\.0', metrics), metrics
    mine = [line for line in json_logs.lines() if line.get("request_id") == "req-boom-1"]
    errors = [line for line in mine if line.get("level") == "error"
              and line.get("logger") == "lvmcal.errors"]
    assert len(errors) == 1, mine  # logged once, with its stack
    (exc,) = errors[0]["exception"]
    assert exc["exc_type"] == "RuntimeError" and exc["frames"][-1]["name"] == "explode"


# -- the broker unreachable: 202 at once, the job left for the reconciler ---------------


def test_uploads_answer_202_with_the_broker_down(env, monkeypatch):
    monkeypatch.setenv("LVMCAL_BROKER_URL", f"redis://127.0.0.1:{free_port()}/0")  # closed
    get_settings.cache_clear()
    reset_engine()
    from workers import celery_app

    celery_app.get_publisher.cache_clear()
    publisher = celery_app.get_publisher()
    calls: list[dict] = []
    real_send = publisher.send_task

    def spy(name, *args, **options):
        calls.append({"name": name, **options})
        return real_send(name, *args, **options)

    monkeypatch.setattr(publisher, "send_task", spy)
    app = create_app(reconciler=False)
    with _serve(app) as base, httpx.Client(base_url=base, timeout=60) as http:
        assert http.post("/v1/networks", json={"id": "cell-b", "name": "B",
                                               "kind": "multilateration"}).status_code == 201

        def upload(i: int) -> httpx.Response:
            with httpx.Client(base_url=base, timeout=60) as c:
                return c.post("/v1/sessions", json=_body("cell-b", seed=100 + i))

        with ThreadPoolExecutor(8) as pool:
            answers = list(pool.map(upload, range(8)))
    assert [r.status_code for r in answers] == [202] * 8, [r.text for r in answers]
    jobs = [calls_ for calls_ in calls if calls_["name"] == "lvmcal.run_job"]
    assert len(jobs) == 8 and all(c["retry"] is False for c in jobs), calls
    opts = publisher.conf.broker_transport_options
    assert opts["socket_connect_timeout"] == opts["socket_timeout"] == 1.0
    assert opts["max_retries"] == 0
    eng = create_engine(get_settings().sqlalchemy_url)
    with eng.connect() as c:
        rows = c.execute(text("SELECT status, published_at FROM jobs")).all()
    eng.dispose()
    assert len(rows) == 8 and all(r == ("queued", None) for r in rows), rows
    celery_app.get_publisher.cache_clear()
