"""Request ids, structured logs, secrets masked in them, and the Prometheus metrics."""

from __future__ import annotations

import io
import json
import logging
import re
from datetime import timedelta

import numpy as np
import pytest
import structlog
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import Column, Integer, MetaData, String, Table, update

from service.api import observability
from service.db.engine import get_engine, unit_of_work
from service.db.models import Job, utcnow
from service.logging import configure_logging, logging_config, mask, uvicorn_log_config
from service.metrics import DatabaseCollector, quantile
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload

SUBMITTER = {"X-Roles": "submitter"}
PG_URL = "postgresql+psycopg://lvmcal:s3cr3t-pw@db.plant.local:5432/lvmcal"


class LogCapture:
    """The JSON lines the structured handler writes (to a buffer instead of stderr)."""

    def __init__(self):
        self.buf = io.StringIO()
        self.capture()

    def capture(self) -> None:
        """Point the root logger's structured handler at the buffer (after a dictConfig)."""
        for h in logging.getLogger().handlers:
            if isinstance(h.formatter, structlog.stdlib.ProcessorFormatter):
                h.setStream(self.buf)

    def lines(self) -> list[dict]:
        """The lines written since the last call, parsed."""
        text, self.buf = self.buf.getvalue(), io.StringIO()
        self.capture()
        return [json.loads(line) for line in text.splitlines()]


@pytest.fixture
def json_logs():
    """``configure_logging(json=True)`` for this test; the logging set-up is restored after."""
    names = list(logging_config(json=True)["loggers"])
    saved = {n: (lg.handlers[:], lg.level, lg.propagate)
             for n in [None, *names] for lg in [logging.getLogger(n)]}
    configure_logging(json=True, level="INFO")
    yield LogCapture()
    for n, (handlers, level, propagate) in saved.items():
        lg = logging.getLogger(n)
        lg.handlers[:], lg.propagate = handlers, propagate
        lg.setLevel(level)
    logging.captureWarnings(False)
    structlog.reset_defaults()


def _upload(client, network: str, seed: int):
    rng = np.random.default_rng(seed)
    st, home, tg = selfcal_truth(rng, m=12)
    body = selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001)
    r = client.post("/v1/sessions", json=body, headers=SUBMITTER)
    assert r.status_code == 202, r.text
    return r.json()["job"]["id"]


def _scrape(client) -> dict[tuple[str, tuple], float]:
    """/metrics as {(sample name, sorted labels): value}."""
    r = client.get("/metrics")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for fam in text_string_to_metric_families(r.text) for s in fam.samples}


def _value(samples, name: str, **labels) -> float | None:
    return samples.get((name, tuple(sorted(labels.items()))))


# --- request ids -------------------------------------------------------------------------

def test_a_request_id_is_generated_and_echoed(client):
    a = client.get("/v1/health/live").headers["X-Request-ID"]
    b = client.get("/v1/health/live").headers["X-Request-ID"]
    assert re.fullmatch(r"[0-9a-f]{32}", a) and re.fullmatch(r"[0-9a-f]{32}", b)
    assert a != b


def test_the_clients_request_id_is_kept(client):
    rid = "mes-7/req 0042:abc"
    for path in ("/v1/health/live", "/v1/jobs/nope", "/no/such/route"):  # 200, 404, 404
        assert client.get(path, headers={"X-Request-ID": rid}).headers["X-Request-ID"] == rid


@pytest.mark.parametrize("bad", [b"x" * 129, "caf\u00e9".encode(), b"a\x7fb", b"", b"   "])
def test_an_unacceptable_request_id_is_replaced(client, bad):
    got = client.get("/v1/health/live", headers={"X-Request-ID": bad}).headers["X-Request-ID"]
    assert got.encode() != bad and re.fullmatch(r"[0-9a-f]{32}", got)


def test_a_request_id_of_128_characters_is_accepted():
    assert observability.request_id_from("a" * 128) == "a" * 128
    assert observability.request_id_from("  id-1 ") == "id-1"
    assert observability.request_id_from("a\nb") != "a\nb"  # no log injection


def test_the_request_id_is_on_the_413_of_the_size_limit(env, monkeypatch):
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.settings import get_settings

    monkeypatch.setenv("LVMCAL_MAX_BODY_BYTES", "100")
    get_settings.cache_clear()
    with TestClient(create_app()) as c:
        r = c.post("/v1/sessions", content=b"{" + b" " * 200 + b"}",
                   headers={"X-Request-ID": "big-1", "Content-Type": "application/json"})
        assert r.status_code == 413 and r.headers["X-Request-ID"] == "big-1"
        assert _value(_scrape(c), "lvmcal_http_requests_total", method="POST",
                      route="unmatched", status="413") == 1  # refused before routing


# --- structured logs ---------------------------------------------------------------------

def test_every_line_of_a_request_carries_its_request_id(client, json_logs):
    from fastapi import HTTPException

    def boom(job_id: str):  # a route that logs through the standard library, then fails
        log = logging.getLogger("tests.observability")
        log.info("looking at %s", job_id)
        try:
            raise KeyError(job_id)
        except KeyError:
            log.exception("not there")
        raise HTTPException(418, "teapot")

    client.app.add_api_route("/v1/test-boom/{job_id}", boom)
    r = client.get("/v1/test-boom/j-17", headers={"X-Request-ID": "req-42"})
    assert r.status_code == 418
    lines = json_logs.lines()
    mine = [line for line in lines if line.get("request_id") == "req-42"]
    by_event = {line["event"]: line for line in mine}
    assert set(by_event) == {"looking at j-17", "not there", "request"}, lines
    for line in mine:
        assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d+Z", line["timestamp"])
    assert by_event["looking at j-17"]["logger"] == "tests.observability"
    assert by_event["looking at j-17"]["level"] == "info"
    (exc,) = by_event["not there"]["exception"]  # a structured stack, not text
    assert exc["exc_type"] == "KeyError" and exc["frames"][-1]["name"] == "boom"
    access = by_event["request"]
    assert access["logger"] == "lvmcal.access"
    assert (access["method"], access["route"], access["path"], access["status"]) == (
        "GET", "/v1/test-boom/{job_id}", "/v1/test-boom/j-17", 418)
    assert access["duration_ms"] >= 0 and access["client"] == "testclient"
    # one access line per request, and the next request has another id
    client.get("/v1/health/live")
    (other,) = [line for line in json_logs.lines() if line["event"] == "request"]
    assert other["request_id"] not in ("req-42", None)


def test_uvicorn_lines_come_out_as_json_and_its_access_log_is_off(json_logs):
    logging.config.dictConfig(uvicorn_log_config(json=True, level="INFO"))  # as uvicorn does
    json_logs.capture()
    logging.getLogger("uvicorn.error").info("Uvicorn running on %s", "http://127.0.0.1:8000")
    logging.getLogger("uvicorn.access").info('127.0.0.1 - "GET / HTTP/1.1" 200')
    logging.getLogger("celery.worker").warning("celery says %d", 3)
    lines = json_logs.lines()
    assert [(line["logger"], line["event"]) for line in lines] == [
        ("uvicorn.error", "Uvicorn running on http://127.0.0.1:8000"),
        ("celery.worker", "celery says 3")]


def test_console_format_from_the_environment(monkeypatch):
    monkeypatch.setenv("LVMCAL_LOG_FORMAT", "console")
    fmt = logging_config()["formatters"]["lvmcal"]["processors"][-1]
    assert isinstance(fmt, structlog.dev.ConsoleRenderer)
    monkeypatch.setenv("LVMCAL_LOG_FORMAT", "json")
    fmt = logging_config()["formatters"]["lvmcal"]["processors"][-1]
    assert isinstance(fmt, structlog.processors.JSONRenderer)
    monkeypatch.setenv("LVMCAL_LOG_FORMAT", "xml")
    with pytest.raises(ValueError, match="LVMCAL_LOG_FORMAT"):
        logging_config()


# --- secrets -----------------------------------------------------------------------------

def test_passwords_in_urls_are_masked_in_log_lines(json_logs):
    logging.getLogger("workers.embedded").info("embedded runner r1 (jobs) polling %s", PG_URL)
    structlog.get_logger("tests").info("broker", url="redis://:r3dis-pw@cache:6379/0",
                                       nested={"dsn": ["host=db password=libpq-pw user=x"]})
    try:
        raise ConnectionError(f"cannot connect to {PG_URL}")
    except ConnectionError:
        logging.getLogger("tests").exception("failed")
    raw = json.dumps(json_logs.lines())
    for secret in ("s3cr3t-pw", "r3dis-pw", "libpq-pw"):
        assert secret not in raw
    assert "postgresql+psycopg://lvmcal:***@db.plant.local:5432/lvmcal" in raw
    assert "redis://:***@cache:6379/0" in raw


def test_the_embedded_runners_polling_line_has_no_password(json_logs, monkeypatch):
    import signal

    from service.settings import get_settings
    from workers.embedded import EmbeddedRunner

    monkeypatch.setenv("LVMCAL_DATABASE_URL", PG_URL)
    monkeypatch.setattr(signal, "signal", lambda *_: None)  # leave pytest's handlers alone
    get_settings.cache_clear()
    try:
        runner = EmbeddedRunner(name="r1", role="jobs")
        runner.stopping = True  # log the start-up line, poll nothing
        runner.run_forever()
    finally:
        get_settings.cache_clear()
    (line,) = [line for line in json_logs.lines() if "polling" in line["event"]]
    assert "db.plant.local" in line["event"] and "s3cr3t-pw" not in line["event"]


def test_credentials_are_masked_anywhere_in_the_event():
    event = {"event": "call with Authorization: Bearer tok-1 and x-api-key=key-2",
             "headers": {"Authorization": "Basic dXNlcjpwdw==", "X-API-Key": "key-3",
                         "Accept": "text/csv"},
             "scope": [(b"authorization", b"Bearer tok-4"), (b"host", b"api")],
             "repr": "{'authorization': 'Bearer tok-5'}", "password": "pw-6",
             "count": 3, "none": None}
    out = mask(event)
    flat = json.dumps(out, default=repr)
    for secret in ("tok-1", "key-2", "dXNlcjpwdw", "key-3", "tok-4", "tok-5", "pw-6"):
        assert secret not in flat
    assert out["event"] == "call with Authorization: Bearer *** and x-api-key=***"
    assert out["headers"]["Accept"] == "text/csv" and out["scope"][1] == (b"host", b"api")
    assert (out["count"], out["none"]) == (3, None)
    assert mask("Authorization required; see http://example.org/a@b") == (
        "Authorization required; see http://example.org/a@b")


# --- metrics -----------------------------------------------------------------------------

def test_request_metrics_are_labelled_by_route_template(client):
    for job in ("abc123", "def456", "abc123"):
        assert client.get(f"/v1/jobs/{job}").status_code == 404
    client.post("/v1/jobs/abc123")  # 405: still the route's template
    client.get("/v1/no-such/thing")
    client.get("/openapi.json")  # a route of the app that is not an API route
    text = client.get("/metrics").text
    assert 'lvmcal_http_requests_total{method="GET",route="/v1/jobs/{job_id}",status="404"} 3.0' \
        in text
    assert "abc123" not in text and "def456" not in text and "no-such" not in text
    samples = _scrape(client)
    assert _value(samples, "lvmcal_http_requests_total", method="POST",
                  route="/v1/jobs/{job_id}", status="405") == 1
    assert _value(samples, "lvmcal_http_requests_total", method="GET", route="unmatched",
                  status="404") == 1
    assert _value(samples, "lvmcal_http_request_duration_seconds_count", method="GET",
                  route="/v1/jobs/{job_id}") == 3
    assert _value(samples, "lvmcal_http_requests_total", method="GET", route="/openapi.json",
                  status="200") == 1
    assert _value(samples, "lvmcal_http_requests_total", method="GET", route="/metrics",
                  status="200") == 1  # the one before: a scrape is counted once answered
    assert not any(name.endswith("_created") for name, _ in samples)


def test_queue_depth_report_backlog_and_job_durations(client, network):
    samples = _scrape(client)
    assert _value(samples, "lvmcal_jobs", status="queued") == 0
    ids = [_upload(client, network, seed) for seed in range(4)]
    samples = _scrape(client)
    assert _value(samples, "lvmcal_jobs", status="queued") == 4
    assert _value(samples, "lvmcal_jobs", status="succeeded") == 0
    assert _value(samples, "lvmcal_reports_backlog") == 0
    assert _value(samples, "lvmcal_jobs_oldest_queued_age_seconds") >= 0
    # two finish (one long ago: in the totals, not in the quantiles' window), one renders
    now = utcnow()
    with unit_of_work() as db:
        for job_id, seconds, ago, report in ((ids[0], 2.0, 0, "pending"),
                                             (ids[1], 6.0, 0, "rendering"),
                                             (ids[2], 50.0, 86400, "ready")):
            db.execute(update(Job).where(Job.id == job_id).values(
                status="succeeded", started_at=now, duration_s=seconds, report_status=report,
                finished_at=now - timedelta(seconds=ago)))
    samples = _scrape(client)
    assert _value(samples, "lvmcal_jobs", status="queued") == 1
    assert _value(samples, "lvmcal_jobs", status="succeeded") == 3
    assert _value(samples, "lvmcal_reports_backlog") == 2
    labels = {"kind": "multilateration.selfcal", "status": "succeeded"}
    assert _value(samples, "lvmcal_job_duration_seconds_count", **labels) == 3
    assert _value(samples, "lvmcal_job_duration_seconds_sum", **labels) == 58.0
    assert _value(samples, "lvmcal_job_duration_seconds", quantile="0.5", **labels) == 4.0
    assert _value(samples, "lvmcal_job_duration_seconds", quantile="0.95", **labels) == 5.8
    assert _value(samples, "lvmcal_metrics_source_up", source="jobs") == 1


def test_quantiles_interpolate_and_are_nan_when_empty():
    assert quantile([1.0, 2.0, 3.0, 4.0], 0.5) == 2.5
    assert quantile([7.0], 0.95) == 7.0
    assert np.isnan(quantile([], 0.5))


def _families(collector) -> dict[str, list]:
    return {f.name: f.samples for f in collector.collect()}


def test_without_webhook_tables_the_collector_still_answers(env):
    got = _families(DatabaseCollector(metadata=MetaData()))  # webhook models not defined
    assert "lvmcal_jobs" in got and "lvmcal_webhook_deliveries" not in got
    assert [s.labels for s in got["lvmcal_metrics_source_up"]] == [{"source": "jobs"}]


def test_webhook_tables_not_migrated_leave_their_metrics_out(env, monkeypatch, caplog):
    import service.metrics as metrics

    monkeypatch.setattr(metrics, "WEBHOOK_DELIVERIES_TABLE", "obs_no_such_table")
    md = MetaData()
    Table("obs_no_such_table", md, Column("id", Integer, primary_key=True),
          Column("status", String(16)))
    with caplog.at_level(logging.WARNING, logger="service.metrics"):
        got = _families(DatabaseCollector(metadata=md))
    assert "lvmcal_webhook_deliveries" not in got and "lvmcal_jobs" in got
    up = {s.labels["source"]: s.value for s in got["lvmcal_metrics_source_up"]}
    assert up == {"jobs": 1, "webhooks": 0}
    assert any("webhooks failed" in r.getMessage() for r in caplog.records)


def test_webhook_deliveries_and_failures(env, monkeypatch):
    import service.metrics as metrics

    monkeypatch.setattr(metrics, "WEBHOOK_DELIVERIES_TABLE", "obs_deliveries")
    monkeypatch.setattr(metrics, "WEBHOOK_ATTEMPTS_TABLE", "obs_attempts")
    md = MetaData()
    deliveries = Table("obs_deliveries", md, Column("id", Integer, primary_key=True),
                       Column("status", String(16)))
    attempts = Table("obs_attempts", md, Column("id", Integer, primary_key=True),
                     Column("outcome", String(16)))
    md.create_all(get_engine())
    try:
        with get_engine().begin() as c:
            c.execute(deliveries.insert(), [{"status": s} for s in
                                            ("pending", "pending", "failed", "succeeded")])
            c.execute(attempts.insert(), [{"outcome": o} for o in
                                          ("failed", "failed", "succeeded", "lease_expired")])
        got = _families(DatabaseCollector(metadata=md))
    finally:
        md.drop_all(get_engine())
    states = {s.labels["state"]: s.value for s in got["lvmcal_webhook_deliveries"]}
    assert (states["pending"], states["failed"], states["succeeded"]) == (2, 1, 1)
    assert states.get("cancelled", 0) == 0
    assert [s.value for s in got["lvmcal_webhook_failures"]] == [2]  # failed attempts


def test_a_broken_database_leaves_metrics_out_but_scrapes(client, monkeypatch, caplog):
    def broken(_self):
        raise ConnectionError(f"cannot reach {PG_URL}")

    monkeypatch.setattr(DatabaseCollector, "_connection", broken)
    with caplog.at_level(logging.WARNING, logger="service.metrics"):
        samples = _scrape(client)
    assert not any(name.startswith("lvmcal_jobs") for name, _ in samples)
    assert _value(samples, "lvmcal_metrics_source_up", source="jobs") == 0
    assert any(name == "process_cpu_seconds_total" for name, _ in samples)
    assert any("jobs failed" in r.getMessage() for r in caplog.records)


def test_a_mounts_template_is_its_prefix():
    from starlette.routing import Mount

    routes = [Mount("/static", app=lambda *_: None)]
    scope = {"type": "http", "method": "GET", "path": "/static/a/b.js", "root_path": ""}
    assert observability.route_template(scope, routes) == "/static/{path}"
    assert observability.route_template({**scope, "path": "/other"}, routes) == "unmatched"


def test_the_middleware_passes_streamed_bodies_through_unbuffered():
    import asyncio

    from prometheus_client import CollectorRegistry

    async def app(scope, receive, send):
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"x-request-id", b"app-set")]})
        for chunk in (b"a", b"b", b"c"):
            await send({"type": "http.response.body", "body": chunk, "more_body": True})
            assert sent[-1]["body"] == chunk  # forwarded before the next chunk is made
        await send({"type": "http.response.body", "body": b""})

    sent: list[dict] = []

    async def send(message):
        sent.append(message)

    async def receive():
        return {"type": "http.request", "body": b""}

    mw = observability.RequestObservability(
        app, observability.HttpMetrics(CollectorRegistry()))
    scope = {"type": "http", "method": "GET", "path": "/s", "headers": [(b"x-request-id", b"r-9")]}
    asyncio.run(mw(scope, receive, send))
    assert [m["type"] for m in sent] == ["http.response.start"] + ["http.response.body"] * 4
    assert sent[0]["headers"] == [(b"x-request-id", b"r-9")]  # one header: the request's id


def test_the_runners_log_lines_of_a_job_carry_its_id(client, network, json_logs):
    from workers.embedded import EmbeddedRunner

    job_id = _upload(client, network, seed=5)
    json_logs.lines()
    assert EmbeddedRunner(name="r1", role="jobs").run_once() == 1
    lines = json_logs.lines()
    outcome = [line for line in lines if line["event"] == f"job {job_id}: succeeded"]
    assert outcome and outcome[0]["job_id"] == job_id and outcome[0]["logger"] == "workers.embedded"
    assert all(line.get("job_id") == job_id for line in lines), lines
