"""Webhooks in-process: subscriptions, signed deliveries of a real job flow to a receiver on
127.0.0.1, retries after the receiver was down, the lease, drift, site scoping.

:class:`Receiver` is also used by tests/integration/test_webhook_delivery.py.
"""

from __future__ import annotations

import base64
import json
import threading
from datetime import timedelta
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
from sqlalchemy import func, select, update
from standardwebhooks import Webhook
from standardwebhooks.webhooks import WebhookVerificationError

from service.audit import append_event
from service.db.engine import unit_of_work
from service.db.models import utcnow
from service.db.webhook_models import WebhookDelivery, WebhookSubscription
from service.registry.versions import create_version
from service.settings import get_settings
from service.usecases.jobs import execute_job
from service.webhooks import delivery, dispatch
from service.webhooks.settings import webhook_settings
from tests.integration.conftest import free_port, wait_for
from tests.service.test_registry_support import (
    NOMINAL_STATIONS,
    add_version,
    calibration_from,
    make_network,
    plausible_covariance,
)
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload

ADMIN = {"X-Actor": "ada", "X-Roles": "admin"}
REVIEWER = {"X-Actor": "rita", "X-Roles": "reviewer"}
FAST_RETRIES = {"LVMCAL_WEBHOOK_BACKOFF_BASE_S": "0.05", "LVMCAL_WEBHOOK_BACKOFF_MAX_S": "0.2",
                "LVMCAL_WEBHOOK_TIMEOUT_S": "20"}


class Receiver:
    """A webhook endpoint on 127.0.0.1 (threads of http.server) that verifies every
    request's signature with ``standardwebhooks.Webhook(secret).verify``.

    ``answers``: what to answer the next requests with, in turn (HTTP status codes, or
    "sleep" = hold the request until :meth:`stop`); 200 once they are used up. Requests are
    recorded when they arrive: ``requests`` = [{id, verified, payload, answer}].
    """

    def __init__(self, port: int | None = None, secret: str | None = None):
        self.port = port or free_port()
        self.secret = secret
        self.answers: list[int | str] = []
        self.requests: list[dict] = []
        self._lock = threading.Lock()
        self._release = threading.Event()
        self._server: ThreadingHTTPServer | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/hooks/lvmcal"

    def start(self) -> Receiver:
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                receiver._handle(self, self.rfile.read(int(self.headers["Content-Length"])))

            def log_message(self, *_args):
                pass

        self._release.clear()
        self._server = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        self._server.daemon_threads, self._server.block_on_close = True, False
        threading.Thread(target=self._server.serve_forever, daemon=True).start()
        return self

    def stop(self) -> None:
        self._release.set()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    def _handle(self, h: BaseHTTPRequestHandler, body: bytes) -> None:
        headers = dict(h.headers.items())
        try:
            payload, verified = Webhook(self.secret).verify(body, headers), True
        except WebhookVerificationError:
            payload, verified = json.loads(body), False
        with self._lock:
            answer = self.answers.pop(0) if self.answers else 200
            self.requests.append({"id": h.headers["webhook-id"], "verified": verified,
                                  "payload": payload, "answer": answer})
        if answer == "sleep":
            self._release.wait(120)
            answer = 200
        try:
            h.send_response(int(answer))
            h.send_header("Content-Length", "2")
            h.end_headers()
            h.wfile.write(b"ok")
        except OSError:  # the sender is gone (killed while waiting)
            pass

    def of_type(self, event_type: str) -> list[dict]:
        with self._lock:
            return [r for r in self.requests if r["payload"]["type"] == event_type]


@pytest.fixture(autouse=True)
def fast_retries(monkeypatch):
    for k, v in FAST_RETRIES.items():
        monkeypatch.setenv(k, v)
    webhook_settings.cache_clear()
    yield
    webhook_settings.cache_clear()


@pytest.fixture
def receiver():
    r = Receiver().start()
    yield r
    r.stop()


def subscribe(client, network: str, url: str, headers=ADMIN, **body) -> dict:
    r = client.post(f"/v1/networks/{network}/webhooks", json={"url": url, **body},
                    headers=headers)
    assert r.status_code == 201, r.text
    return r.json()


def deliveries(client, network: str, webhook_id: str, **params) -> list[dict]:
    r = client.get(f"/v1/networks/{network}/webhooks/{webhook_id}/deliveries", params=params,
                   headers=ADMIN)
    assert r.status_code == 200, r.text
    return r.json()["items"]


def _selfcal_body(network: str, seed: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    st, home, tg = selfcal_truth(rng, m=20)
    return selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001,
                          nominal=st + rng.uniform(-100, 100, st.shape))


def _run_job(client, body: dict) -> str:
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 202, r.text
    job_id = r.json()["job"]["id"]
    assert execute_job(job_id, "test-worker") == "succeeded"
    return job_id


def _deliver_all() -> None:
    """Send every due delivery here, as a worker would."""
    while delivery.deliver_due("test-sender"):
        pass


def test_subscriptions_are_admin_only_validated_and_the_secret_shown_once(client, network):
    base = f"/v1/networks/{network}/webhooks"
    body = {"url": "https://mes.example.com/hook", "event_types": ["job.failed"]}
    assert client.post(base, json=body, headers=REVIEWER).status_code == 403
    r = client.post(base, json={"url": "ftp://mes.example.com/hook"}, headers=ADMIN)
    assert r.status_code == 422
    assert [(e["field"], e["reason"]) for e in r.json()["errors"]] == [("url", "url_scheme")]
    r = client.post(base, json={**body, "event_types": ["job.done"]}, headers=ADMIN)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "event_types[0]"
    created = subscribe(client, network, **body)
    assert created["secret"].startswith("whsec_")
    assert len(base64.b64decode(created["secret"].removeprefix("whsec_"))) == 32
    listed = client.get(base, headers=ADMIN).json()
    assert [w["id"] for w in listed["items"]] == [created["id"]]
    assert "secret" not in listed["items"][0] and listed["items"][0]["event_types"] == [
        "job.failed"]
    one = client.get(f"{base}/{created['id']}", headers=ADMIN).json()
    assert one["url"] == body["url"] and "secret" not in one
    assert client.delete(f"{base}/{created['id']}", headers=ADMIN).status_code == 204
    assert client.get(f"{base}/{created['id']}", headers=ADMIN).status_code == 404
    assert client.get(base, headers=ADMIN).json()["items"] == []


def test_webhooks_of_another_sites_network_are_invisible(client):
    site_a = {**ADMIN, "X-Site": "a"}
    site_b = {**ADMIN, "X-Site": "b"}
    r = client.post("/v1/networks", json={"id": "cell-a", "name": "A", "kind": "multilateration"},
                    headers={"X-Site": "a"})
    assert r.status_code == 201, r.text
    wid = subscribe(client, "cell-a", "https://a.example.com/hook", headers=site_a)["id"]
    base = "/v1/networks/cell-a/webhooks"
    assert client.get(base, headers=site_a).status_code == 200
    for method, path in [("GET", base), ("GET", f"{base}/{wid}"),
                         ("GET", f"{base}/{wid}/deliveries"), ("DELETE", f"{base}/{wid}")]:
        assert client.request(method, path, headers=site_b).status_code == 404, (method, path)
    r = client.post(base, json={"url": "https://b.example.com/"}, headers=site_b)
    assert r.status_code == 404
    assert client.get(f"{base}/{wid}", headers=site_a).status_code == 200  # not deleted


def test_a_job_flow_arrives_signed_and_the_log_shows_it(client, network, receiver):
    every = subscribe(client, network, receiver.url)
    receiver.secret = every["secret"]
    only_failures = subscribe(client, network, "http://127.0.0.1:9/never",
                              event_types=["job.failed"])
    job_id = _run_job(client, _selfcal_body(network))
    base = f"/v1/networks/{network}/versions/1"
    r = client.post(f"{base}/approve", headers=REVIEWER,
                    json={"meaning": "residuals and uncertainties reviewed"})
    assert r.status_code == 200, r.text
    assert client.post(f"{base}/activate", headers=REVIEWER, json={}).status_code == 200
    _deliver_all()

    assert all(r["verified"] for r in receiver.requests)
    types = [r["payload"]["type"] for r in receiver.requests]
    assert sorted(types) == ["job.succeeded", "version.activated", "version.approved",
                             "version.created"]
    job = receiver.of_type("job.succeeded")[0]["payload"]["data"]
    assert job["job_id"] == job_id and job["network_id"] == network
    assert job["created_version"]["number"] == 1 and job["links"]["job"] == f"/v1/jobs/{job_id}"
    activated = receiver.of_type("version.activated")[0]["payload"]["data"]
    assert (activated["number"], activated["status"], activated["actor"]) == (1, "active",
                                                                              "rita")
    log = deliveries(client, network, every["id"])
    types = [d["event_type"] for d in log]  # newest first (the last two: one transaction)
    assert types[:2] == ["version.activated", "version.approved"]
    assert sorted(types[2:]) == ["job.succeeded", "version.created"]
    assert {d["id"] for d in log} == {r["id"] for r in receiver.requests}
    for d in log:
        assert (d["status"], d["attempts"], d["last_status_code"]) == ("succeeded", 1, 200)
        assert [(a["outcome"], a["status_code"]) for a in d["attempt_log"]] == [
            ("succeeded", 200)]
    page = client.get(f"/v1/networks/{network}/webhooks/{every['id']}/deliveries",
                      params={"limit": 3}, headers=ADMIN).json()
    rest = deliveries(client, network, every["id"], cursor=page["next_cursor"])
    assert [d["id"] for d in page["items"] + rest] == [d["id"] for d in log]
    assert deliveries(client, network, only_failures["id"]) == []  # filtered by type


def test_receiver_down_then_up_is_redelivered_with_the_same_id(client, network):
    receiver = Receiver()  # not started: connection refused
    sub = subscribe(client, network, receiver.url, event_types=["job.succeeded"])
    receiver.secret = sub["secret"]
    _run_job(client, _selfcal_body(network))
    assert delivery.deliver_due("test-sender") == 1
    (d,) = deliveries(client, network, sub["id"])
    assert (d["status"], d["attempts"], d["last_status_code"]) == ("pending", 1, None)
    assert d["last_error"].startswith("ConnectError")
    receiver.answers = [500]
    receiver.start()
    try:
        wait_for(lambda: delivery.deliver_due("test-sender") == 0 and deliveries(
            client, network, sub["id"], status="succeeded"), 30, "the redelivery")
    finally:
        receiver.stop()
    (d,) = deliveries(client, network, sub["id"])
    assert (d["status"], d["attempts"], d["last_status_code"], d["last_error"]) == (
        "succeeded", 3, 200, None)
    log = [(a["number"], a["outcome"], a["status_code"]) for a in d["attempt_log"]]
    assert log == [(1, "failed", None), (2, "failed", 500), (3, "succeeded", 200)]
    assert d["attempt_log"][1]["error"].startswith("HTTP 500")
    assert [(r["id"], r["verified"], r["answer"]) for r in receiver.requests] == [
        (d["id"], True, 500), (d["id"], True, 200)]


def test_gives_up_after_max_attempts_and_redelivers_on_request(client, network, receiver,
                                                               monkeypatch):
    monkeypatch.setenv("LVMCAL_WEBHOOK_MAX_ATTEMPTS", "2")
    webhook_settings.cache_clear()
    sub = subscribe(client, network, receiver.url, event_types=["job.succeeded"])
    receiver.secret, receiver.answers = sub["secret"], [503, 503]
    _run_job(client, _selfcal_body(network))
    wait_for(lambda: delivery.deliver_due("test-sender") == 0 and deliveries(
        client, network, sub["id"], status="failed"), 30, "the delivery to fail")
    (d,) = deliveries(client, network, sub["id"])
    assert (d["attempts"], d["max_attempts"], d["last_status_code"]) == (2, 2, 503)
    url = f"/v1/networks/{network}/webhooks/{sub['id']}/deliveries/{d['id']}/redeliver"
    r = client.post(url, headers=ADMIN)
    assert r.status_code == 202 and r.json()["status"] == "pending"
    assert client.post(url, headers=ADMIN).status_code == 409  # already pending
    _deliver_all()
    d = client.get(d["links"]["self"], headers=ADMIN).json()
    assert (d["status"], d["attempts"]) == ("succeeded", 3)
    assert [r["answer"] for r in receiver.requests] == [503, 503, 200]


def test_a_lease_is_exclusive_until_it_expires(client, network):
    sub = subscribe(client, network, "http://127.0.0.1:9/unused")
    _run_job(client, _selfcal_body(network))
    (d, _other) = deliveries(client, network, sub["id"])
    first = delivery.claim(d["id"], "worker-1")
    assert first is not None and first.attempt == 1
    assert delivery.claim(d["id"], "worker-2") is None  # held
    with unit_of_work() as db:  # worker-1 went silent past its lease
        db.execute(update(WebhookDelivery).where(WebhookDelivery.id == d["id"])
                   .values(lease_expires_at=utcnow() - timedelta(seconds=1)))
    second = delivery.claim(d["id"], "worker-2")
    assert second is not None and second.attempt == 2
    assert delivery.finish(first, 200, None) == "lost"  # worker-1 woke up: not its delivery
    assert delivery.finish(second, 200, None) == "succeeded"
    d = client.get(f"/v1/networks/{network}/webhooks/{sub['id']}/deliveries/{d['id']}",
                   headers=ADMIN).json()
    assert d["status"] == "succeeded" and d["attempts"] == 2
    assert [(a["worker"], a["outcome"]) for a in d["attempt_log"]] == [
        ("worker-1", "lease_expired"), ("worker-2", "succeeded")]


def test_drift_flagged_once_for_a_version_whose_station_moved(client, network, receiver):
    sub = subscribe(client, network, receiver.url,
                    event_types=["drift.flagged", "version.created"])
    receiver.secret = sub["secret"]
    cov = plausible_covariance(np.random.default_rng(5))
    moved = NOMINAL_STATIONS.copy()
    moved[3] += [0.5, -0.3, 0.4]  # B4 moved by ~0.7 mm, sigmas ~0.01 mm
    for stations in (NOMINAL_STATIONS, NOMINAL_STATIONS, moved):
        add_version(network, calibration_from(stations, cov))
    _deliver_all()
    assert len(receiver.of_type("version.created")) == 3
    (drift,) = [r["payload"]["data"] for r in receiver.of_type("drift.flagged")]
    assert (drift["number"], drift["previous_number"]) == (3, 2)
    assert drift["flagged_stations"] == ["B4"] and drift["stations"][0]["station"] == "B4"
    assert drift["links"]["diff"] == f"/v1/networks/{network}/versions/diff?from=2&to=3"
    diff = client.get(drift["links"]["diff"]).json()  # the same test as the diff route's
    assert diff["flagged_stations"] == ["B4"]


def test_deliveries_commit_with_the_change_and_deletion_cancels_them(client, network):
    sub = subscribe(client, network, "http://127.0.0.1:9/unused")
    job_id = _run_job(client, _selfcal_body(network))
    assert {d["status"] for d in deliveries(client, network, sub["id"])} == {"pending"}
    with pytest.raises(RuntimeError), unit_of_work() as db:
        append_event(db, actor="x", action="job.failed", subject_type="job",
                     subject_id=job_id, network_id=network,
                     details={"reason": "x", "message": "y"})
        assert db.scalar(select(func.count()).select_from(WebhookDelivery)) == 3
        raise RuntimeError("the change rolls back, and its delivery with it")
    assert len(deliveries(client, network, sub["id"])) == 2
    client.delete(f"/v1/networks/{network}/webhooks/{sub['id']}", headers=ADMIN)
    with unit_of_work() as db:
        statuses = set(db.execute(select(WebhookDelivery.status)).scalars())
    assert statuses == {"cancelled"}
    assert delivery.deliver_due("test-sender") == 0


def test_a_commit_that_enqueued_asks_the_workers_once_a_rollback_never(env, monkeypatch):
    calls: list[int] = []
    monkeypatch.setattr(dispatch, "request_delivery", lambda: calls.append(1))
    monkeypatch.setenv("LVMCAL_BROKER_URL", "redis://127.0.0.1:1/0")  # distributed, unused
    get_settings.cache_clear()
    net = make_network()
    with unit_of_work() as db:
        db.add(WebhookSubscription(network_id=net, url="http://127.0.0.1:9/", secret="whsec_x",
                                   created_by="t"))
    assert calls == []
    cov = plausible_covariance(np.random.default_rng(1))
    add_version(net, calibration_from(NOMINAL_STATIONS, cov))  # version.created: one request
    assert calls == [1]
    with pytest.raises(RuntimeError), unit_of_work() as db:
        create_version(db, network_id=net, job_id="j", calib=calibration_from(
            NOMINAL_STATIONS, cov), inputs=[], actor="alice")
        raise RuntimeError("rolled back")
    with unit_of_work() as db:  # a later commit of the same kind of session asks nothing
        db.execute(select(1))
    assert calls == [1]
