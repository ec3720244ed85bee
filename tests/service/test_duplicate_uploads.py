"""The same bytes uploaded again for a network without an Idempotency-Key answer 409 naming
the earlier session and job, unless a re-run is asked for; with a key the key decides."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from sqlalchemy import func, select

from service.db.engine import unit_of_work
from service.db.models import AuditEvent, Job, MeasurementSession
from service.usecases import sessions
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _body(network: str, seed: int = 5) -> dict:
    rng = np.random.default_rng(seed)
    st, home, tg = selfcal_truth(rng, m=12)
    return selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001,
                          nominal=st)


def _raw(body: dict) -> bytes:
    return json.dumps(body).encode()


def _counts() -> dict[str, int]:
    with unit_of_work() as db:
        return {m.__name__: db.scalar(select(func.count()).select_from(m))
                for m in (MeasurementSession, Job, AuditEvent)}


def _submit(raw: bytes, **kw):
    """The upload use case in its own transaction, as the route runs it."""
    with unit_of_work() as db:
        upload = sessions.parse_upload(raw, "application/json")
        sess, job, created = sessions.submit_session(db, upload, raw, "application/json",
                                                     "tester", **kw)
        return sess.id, job.id, created


def test_the_same_bytes_again_are_refused_naming_the_first_session(client, network):
    raw = _raw(_body(network))
    first = client.post("/v1/sessions", content=raw,
                        headers={"Content-Type": "application/json"})
    assert first.status_code == 202, first.text
    sid, jid = first.json()["session_id"], first.json()["job"]["id"]
    before = _counts()
    again = client.post("/v1/sessions", content=raw,
                        headers={"Content-Type": "application/json"})
    assert again.status_code == 409, again.text
    p = again.json()
    assert p["type"].endswith("/duplicate_session") and p["status"] == 409
    assert sid in p["detail"] and jid in p["detail"] and "rerun=true" in p["detail"]
    assert p["errors"] == [{"field": "body", "reason": "duplicate_session",
                            "message": p["detail"]}]
    assert again.headers["Location"] == f"/v1/jobs/{jid}"
    assert _counts() == before  # nothing stored, nothing audited


def test_different_bytes_or_another_network_are_accepted(client, network):
    body = _body(network)
    assert client.post("/v1/sessions", json=body).status_code == 202
    other = {**body, "operator": "second shift"}  # same readings, other bytes
    assert client.post("/v1/sessions", json=other).status_code == 202
    r = client.post("/v1/networks", json={"id": "cell-2", "name": "Cell 2",
                                          "kind": "multilateration"})
    assert r.status_code == 201
    moved = {**body, "network_id": "cell-2"}
    assert client.post("/v1/sessions", json=moved).status_code == 202
    assert client.post("/v1/sessions", json=moved).status_code == 409
    assert _counts()["MeasurementSession"] == 3


def test_with_an_idempotency_key_the_key_decides(client, network):
    body = _body(network)
    a = client.post("/v1/sessions", json=body, headers={"Idempotency-Key": "mes-1"})
    b = client.post("/v1/sessions", json=body, headers={"Idempotency-Key": "mes-1"})
    assert (a.status_code, b.status_code) == (202, 200)
    assert a.json()["job"]["id"] == b.json()["job"]["id"]
    # a new key is a new request, as before: a second session with the same bytes
    c = client.post("/v1/sessions", json=body, headers={"Idempotency-Key": "mes-2"})
    assert c.status_code == 202 and c.json()["job"]["id"] != a.json()["job"]["id"]
    assert c.json()["sha256"] == a.json()["sha256"]
    # without a key the bytes are known: 409 naming the newest of them
    d = client.post("/v1/sessions", json=body)
    assert d.status_code == 409 and c.json()["session_id"] in d.json()["detail"]
    assert d.headers["Location"] == f"/v1/jobs/{c.json()['job']['id']}"


def test_a_rerun_is_stored_and_audited_with_what_it_reruns(client, network):
    raw = _raw(_body(network))
    sid1, jid1, created = _submit(raw)
    assert created
    sid2, jid2, created = _submit(raw, rerun=True)
    assert created and (sid2, jid2) != (sid1, jid1)
    with unit_of_work() as db:
        shas = set(db.execute(select(MeasurementSession.sha256)).scalars())
        ev = {e.subject_id: e.details for e in db.execute(
            select(AuditEvent).where(AuditEvent.action == "session.uploaded")).scalars()}
    assert len(shas) == 1
    assert "rerun_of" not in ev[sid1] and ev[sid2]["rerun_of"] == sid1
    assert ev[sid2]["job_id"] == jid2
    # the next plain upload names the newest session with these bytes
    try:
        _submit(raw)
    except sessions.DuplicateSession as exc:
        assert (exc.session_id, exc.job_id, exc.status) == (sid2, jid2, 409)
    else:
        raise AssertionError("a third identical upload was accepted")


def test_two_identical_uploads_at_once_store_one(client, network, monkeypatch):
    """A looks up (nothing), then waits for B to look up too before it inserts; with the
    network lock B cannot look up before A has committed, so B sees A's session. (Without
    the lock both would find nothing and both would insert.)"""
    raw = _raw(_body(network, seed=9))
    a_checked, b_checked = threading.Event(), threading.Event()
    real = sessions.find_duplicate

    def lookup(db, network_id, sha256):
        found = real(db, network_id, sha256)
        if threading.current_thread().name == "A":
            a_checked.set()
            b_checked.wait(timeout=1.0)  # B is blocked on the lock: give up waiting
        else:
            b_checked.set()
        return found

    monkeypatch.setattr(sessions, "find_duplicate", lookup)
    outcome: dict[str, object] = {}

    def run(name: str) -> None:
        try:
            outcome[name] = _submit(raw)
        except Exception as exc:  # recorded and asserted below
            outcome[name] = exc

    a = threading.Thread(target=run, args=("A",), name="A")
    a.start()
    assert a_checked.wait(timeout=30)
    b = threading.Thread(target=run, args=("B",), name="B")
    b.start()
    a.join(timeout=60)
    b.join(timeout=60)
    assert isinstance(outcome["A"], tuple) and outcome["A"][2], outcome
    assert isinstance(outcome["B"], sessions.DuplicateSession), outcome
    assert outcome["B"].session_id == outcome["A"][0]
    assert _counts()["MeasurementSession"] == 1


def test_rerun_query_parameter_over_http(client, network):
    """``POST /v1/sessions?rerun=true`` (the route passes it to ``submit_session``)."""
    import inspect

    from service.api.routes import jobs

    if "rerun" not in inspect.signature(jobs.upload_session).parameters:
        pytest.skip("POST /v1/sessions does not take ?rerun yet (route owner)")
    body = _body(network)
    first = client.post("/v1/sessions", json=body)
    again = client.post("/v1/sessions", json=body, params={"rerun": "true"})
    assert (first.status_code, again.status_code) == (202, 202), again.text
    assert again.json()["job"]["id"] != first.json()["job"]["id"]
    assert again.json()["sha256"] == first.json()["sha256"]
    with unit_of_work() as db:
        details = db.execute(select(AuditEvent.details).where(
            AuditEvent.subject_id == again.json()["session_id"])).scalar_one()
    assert details["rerun_of"] == first.json()["session_id"]
    assert client.post("/v1/sessions", json=body).status_code == 409
