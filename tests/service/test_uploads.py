"""Invalid uploads answer 4xx with an RFC 9457 problem naming the field; nothing is stored."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import func, select

from service.db.engine import unit_of_work
from service.db.models import AuditEvent, Job, MeasurementSession
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _valid(network: str) -> dict:
    rng = np.random.default_rng(1)
    st, home, tg = selfcal_truth(rng, m=12)
    return selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001)


def _counts() -> tuple[int, int, int]:
    with unit_of_work() as db:
        return tuple(db.scalar(select(func.count()).select_from(t))
                     for t in (MeasurementSession, Job, AuditEvent))


def test_valid_upload_is_accepted_with_location(client, network):
    body = _valid(network)
    raw = json.dumps(body).encode()
    r = client.post("/v1/sessions", content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 202, r.text
    job = r.json()["job"]
    assert r.headers["Location"] == f"/v1/jobs/{job['id']}"
    assert job["status"] == "queued"
    got = client.get(f"/v1/sessions/{r.json()['session_id']}/raw")
    assert got.content == raw  # kept verbatim
    import hashlib

    assert r.json()["sha256"] == hashlib.sha256(raw).hexdigest()


def _mutate(body: dict, path: str, value) -> dict:
    body = json.loads(json.dumps(body))
    *head, last = path.split(".")
    cur = body
    for p in head:
        cur = cur[int(p)] if p.isdigit() else cur[p]
    if value is _DELETE:
        del cur[int(last) if last.isdigit() else last]
    elif last.isdigit():
        cur[int(last)] = value
    else:
        cur[last] = value
    return body


_DELETE = object()


@pytest.mark.parametrize(("path", "value", "field", "reason"), [
    ("operator", _DELETE, "operator", "missing"),
    ("data.sigma", _DELETE, "data.sigma", "missing"),
    ("data.bogus", 1, "data.bogus", "extra_forbidden"),
    ("surprise", True, "surprise", "extra_forbidden"),
    ("data.sigma", -1.0, "data.sigma", "greater_than"),
    ("data.lengths.3", [1.0, 2.0, 3.0], "data.lengths[3]", "shape"),
    ("data.stations.0.nominal", [1.0, 2.0], "data.stations[0].nominal[2]", "missing"),
    ("network_id", "no-such-cell", "network_id", "unknown_network"),
    ("kind", "multilateration.nonsense", "kind", "union_tag_invalid"),
    ("measured_at", "2026-12-01T08:00:00", "measured_at", "timezone_aware"),  # no offset
])
def test_invalid_uploads_name_the_field(client, network, path, value, field, reason):
    before = _counts()
    r = client.post("/v1/sessions", json=_mutate(_valid(network), path, value))
    assert 400 <= r.status_code < 500, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    problem = r.json()
    assert problem["status"] == r.status_code
    fields = {(e["field"], e["reason"]) for e in problem["errors"]}
    assert (field, reason) in fields, problem
    assert _counts() == before  # nothing half-written


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_numbers_are_rejected(client, network, token):
    raw = json.dumps(_valid(network)).replace('"sigma": 0.001', f'"sigma": {token}', 1)
    raw = raw.replace('"lengths": [[', f'"lengths": [[{token}, ', 1)
    r = client.post("/v1/sessions", content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    fields = {e["field"] for e in r.json()["errors"]}
    assert "data.sigma" in fields and "data.lengths[0][0]" in fields


def test_oversized_body_is_refused(client, network, monkeypatch):
    from service.settings import get_settings

    limit = get_settings().max_body_bytes
    before = _counts()
    r = client.post("/v1/sessions", content=b"x" * (limit + 1),
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    assert r.json()["errors"][0]["field"] == "body"
    assert _counts() == before


def test_malformed_json_and_wrong_media_type(client, network):
    r = client.post("/v1/sessions", content=b"{not json",
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["errors"]
    r = client.post("/v1/sessions", content=b"a,b", headers={"Content-Type": "text/plain"})
    assert r.status_code == 415


def test_idempotency_key_returns_the_original_job(client, network):
    body = _valid(network)
    h = {"Idempotency-Key": "mes-batch-42"}
    a = client.post("/v1/sessions", json=body, headers=h)
    b = client.post("/v1/sessions", json=body, headers=h)
    assert a.status_code == 202 and b.status_code == 200
    assert a.json()["job"]["id"] == b.json()["job"]["id"]
    body["operator"] = "someone else"
    c = client.post("/v1/sessions", json=body, headers=h)
    assert c.status_code == 422 and c.json()["errors"][0]["field"] == "Idempotency-Key"


def test_networks_crud_and_problem_for_unknown(client, network):
    assert client.get(f"/v1/networks/{network}").json()["kind"] == "multilateration"
    r = client.get("/v1/networks/nope")
    assert r.status_code == 404 and r.headers["content-type"].startswith("application/problem")
    dup = client.post("/v1/networks", json={"id": network, "name": "x", "kind": "wmps"})
    assert dup.status_code == 409
    assert [n["id"] for n in client.get("/v1/networks").json()["items"]] == [network]


def test_health(client):
    from workers.heartbeat import RunnerHeartbeat

    assert client.get("/v1/health/live").json() == {"status": "ok"}
    r = client.get("/v1/health/ready")  # no job runner has beaten yet: not ready
    assert r.status_code == 503 and r.json()["failed"] == ["job_runners"], r.text
    RunnerHeartbeat("embedded", "jobs").beat(first=True)
    r = client.get("/v1/health/ready")
    assert r.status_code == 200 and r.json()["checks"]["database"] == "ok", r.text


def test_openapi_publishes_upload_schema_and_examples(client):
    spec = client.get("/openapi.json").json()
    assert "SessionUpload" in spec["components"]["schemas"]
    examples = spec["paths"]["/v1/sessions"]["post"]["requestBody"]["content"][
        "application/json"]["examples"]
    from schemas.sessions import SESSION_KINDS

    assert set(examples) == set(SESSION_KINDS)  # one example per session kind
    # every published example is a valid upload
    from pydantic import TypeAdapter

    from schemas.sessions import SessionUpload

    for ex in examples.values():
        TypeAdapter(SessionUpload).validate_python(ex["value"])


def test_tolerances_are_configurable_by_a_reviewer_and_audited(client, network):
    body = {"max_parameter_sigma": 0.02, "max_pdop": 2.5}
    r = client.put(f"/v1/networks/{network}/tolerances", json=body)
    assert r.status_code == 403 and r.json()["errors"] == []
    r = client.put(f"/v1/networks/{network}/tolerances", json=body,
                   headers={"X-Actor": "rita", "X-Roles": "reviewer"})
    assert r.status_code == 200 and r.json()["tolerances"]["max_pdop"] == 2.5
    r = client.put(f"/v1/networks/{network}/tolerances", json={"max_pdop": -1},
                   headers={"X-Actor": "rita", "X-Roles": "reviewer"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "max_pdop"
    with unit_of_work() as db:
        actions = list(db.execute(select(AuditEvent.action)).scalars())
    assert actions.count("network.tolerances_changed") == 1
