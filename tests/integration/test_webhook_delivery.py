"""Webhooks sent by worker processes to a receiver on 127.0.0.1 that verifies signatures.

Embedded runner + SQLite by default; Celery workers + PostgreSQL with LVMCAL_TEST_BROKER_URL
and LVMCAL_TEST_DATABASE_URL (the in-test API then runs the reconciler that requests due
deliveries).
"""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from tests.integration.conftest import kill_hard, wait_for
from tests.service.test_webhooks import FAST_RETRIES, Receiver, deliveries, subscribe
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload

#: retries spaced so a test sees the receiver come back well before attempts run out
PATIENT_RETRIES = {**FAST_RETRIES, "LVMCAL_WEBHOOK_BACKOFF_BASE_S": "0.3",
                   "LVMCAL_WEBHOOK_BACKOFF_MAX_S": "1", "LVMCAL_WEBHOOK_MAX_ATTEMPTS": "30"}


@pytest.fixture
def receivers():
    made: list[Receiver] = []

    def make(**kw) -> Receiver:
        made.append(Receiver(**kw))
        return made[-1]

    yield make
    for r in made:
        r.stop()


def _network(client: TestClient, nid: str = "cell-wh") -> str:
    r = client.post("/v1/networks", json={"id": nid, "name": "WH", "kind": "multilateration"})
    assert r.status_code == 201, r.text
    return nid


def _upload(client: TestClient, network: str, seed: int = 4) -> str:
    import numpy as np

    rng = np.random.default_rng(seed)
    st, home, tg = selfcal_truth(rng, m=20)
    body = selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001,
                          nominal=st + rng.uniform(-100, 100, st.shape))
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 202, r.text
    return r.json()["job"]["id"]


def _only(client: TestClient, network: str, webhook_id: str, **want):
    """The webhook's single delivery once it matches ``want`` (status=...), else None."""
    items = deliveries(client, network, webhook_id)
    if len(items) == 1 and all(items[0][k] == v for k, v in want.items()):
        return items[0]
    return None


def test_a_workers_deliveries_arrive_signed(live_env, start_worker, receivers):
    start_worker(**FAST_RETRIES)
    receiver = receivers().start()
    with TestClient(create_app()) as client:
        net = _network(client)
        sub = subscribe(client, net, receiver.url)
        receiver.secret = sub["secret"]
        job_id = _upload(client, net)
        log = wait_for(lambda: [d for d in deliveries(client, net, sub["id"])
                                if d["status"] == "succeeded"][1:] and deliveries(
            client, net, sub["id"]), 90, "two deliveries")
    assert sorted(r["payload"]["type"] for r in receiver.requests) == ["job.succeeded",
                                                                        "version.created"]
    assert all(r["verified"] for r in receiver.requests)
    assert receiver.of_type("job.succeeded")[0]["payload"]["data"]["job_id"] == job_id
    assert sorted(d["id"] for d in log) == sorted(r["id"] for r in receiver.requests)
    assert all(d["attempts"] == 1 and d["attempt_log"][0]["status_code"] == 200 for d in log)


def test_redelivered_after_the_receiver_was_down(live_env, start_worker, receivers):
    start_worker(**PATIENT_RETRIES)
    receiver = receivers()  # not listening yet: connection refused
    with TestClient(create_app()) as client:
        net = _network(client)
        sub = subscribe(client, net, receiver.url, event_types=["job.succeeded"])
        receiver.secret = sub["secret"]
        _upload(client, net)
        wait_for(lambda: (_only(client, net, sub["id"], status="pending") or {}).get(
            "attempts", 0) >= 1, 90, "a refused attempt")
        receiver.start()
        d = wait_for(lambda: _only(client, net, sub["id"], status="succeeded"), 60,
                     "the redelivery")
    *refused, last = d["attempt_log"]
    assert refused and all(a["outcome"] == "failed" and a["error"].startswith("ConnectError")
                           for a in refused)
    assert (last["outcome"], last["status_code"], d["attempts"]) == ("succeeded", 200,
                                                                     len(refused) + 1)
    assert [(r["id"], r["verified"]) for r in receiver.requests] == [(d["id"], True)]


def test_a_worker_killed_while_sending_leaves_the_delivery_to_the_next(live_env, start_worker,
                                                                       receivers):
    receiver = receivers()
    receiver.answers = ["sleep"]  # the first request hangs: its sender is killed meanwhile
    receiver.start()
    doomed = start_worker(**FAST_RETRIES)
    with TestClient(create_app()) as client:
        net = _network(client)
        sub = subscribe(client, net, receiver.url, event_types=["job.succeeded"])
        receiver.secret = sub["secret"]
        _upload(client, net)
        wait_for(lambda: receiver.requests, 90, "the first worker to send")
        kill_hard(doomed)  # SIGKILL while the request is under way
        start_worker(**FAST_RETRIES)
        d = wait_for(lambda: _only(client, net, sub["id"], status="succeeded"), 60,
                     "the next worker to deliver")
    assert [a["outcome"] for a in d["attempt_log"]] == ["lease_expired", "succeeded"]
    assert d["attempts"] == 2 and d["attempt_log"][0]["worker"] != d["attempt_log"][1]["worker"]
    # the receiver got the same webhook-id twice, signed both times (it deduplicates by it)
    assert [(r["id"], r["verified"]) for r in receiver.requests] == [(d["id"], True)] * 2
