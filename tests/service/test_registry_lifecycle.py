"""Life cycle over HTTP: four eyes, no activation without approval, exactly one active."""

from __future__ import annotations

import hashlib
import json
import threading

import numpy as np
import pytest
from sqlalchemy import func, select, text

from service.db.engine import unit_of_work
from service.db.models import AuditEvent, CalibrationVersion
from service.registry import lifecycle
from service.registry.versions import state_hash
from service.security import Actor
from tests.service.test_registry_support import (
    NOMINAL_STATIONS,
    add_version,
    calibration_from,
    plausible_covariance,
)

AUDITOR = {"X-Actor": "audrey", "X-Roles": "auditor"}
ALICE = {"X-Actor": "alice", "X-Roles": "submitter,reviewer"}  # creates the versions
BOB = {"X-Actor": "bob", "X-Roles": "reviewer"}
CAROL = {"X-Actor": "carol", "X-Roles": "submitter"}
MEANING = {"meaning": "reviewed residuals and uncertainties; approved for production use"}
BASE = "/v1/networks/cell-1/versions"


def _versions(network: str, n: int) -> list[int]:
    cov = plausible_covariance(np.random.default_rng(7))
    return [add_version(network, calibration_from(NOMINAL_STATIONS, cov)) for _ in range(n)]


def _approve(client, number: int) -> None:
    r = client.post(f"{BASE}/{number}/approve", json=MEANING, headers=BOB)
    assert r.status_code == 200, r.text


def _status(client, number: int) -> str:
    return client.get(f"{BASE}/{number}").json()["status"]


def test_submitter_cannot_approve_its_own_version(client, network):
    (n,) = _versions(network, 1)
    r = client.post(f"{BASE}/{n}/approve", json=MEANING, headers=ALICE)
    assert r.status_code == 403 and r.json()["type"].endswith("/self_approval"), r.json()
    admin_alice = {"X-Actor": "alice", "X-Roles": "admin"}  # not even as an admin
    assert client.post(f"{BASE}/{n}/approve", json=MEANING, headers=admin_alice
                       ).status_code == 403
    r = client.post(f"{BASE}/{n}/approve", json=MEANING, headers=CAROL)  # no reviewer role
    assert r.status_code == 403 and r.json()["type"].endswith("/missing_role")
    assert _status(client, n) == "candidate"
    r = client.post(f"{BASE}/{n}/approve", json=MEANING, headers=BOB)
    assert r.status_code == 200, r.text
    v = r.json()["version"]
    assert (v["status"], v["reviewed_by"], v["review_meaning"]) == (
        "approved", "bob", MEANING["meaning"])
    assert v["reviewed_at"] is not None
    assert r.headers["ETag"] == f'"{v["state_sha256"]}"'


def test_approval_needs_a_meaning(client, network):
    (n,) = _versions(network, 1)
    r = client.post(f"{BASE}/{n}/approve", json={}, headers=BOB)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "meaning"


def test_unapproved_version_cannot_become_active(client, network):
    (n,) = _versions(network, 1)
    r = client.post(f"{BASE}/{n}/activate", json={}, headers=BOB)
    assert r.status_code == 409
    p = r.json()
    assert p["type"].endswith("/illegal_transition") and "is candidate" in p["detail"]
    assert p["errors"][0]["field"] == "status"
    assert _status(client, n) == "candidate"
    assert client.get(f"{BASE}/active").status_code == 404
    client.post(f"{BASE}/{n}/reject", json={"reason": "bad residuals"}, headers=BOB)
    r = client.post(f"{BASE}/{n}/approve", json=MEANING, headers=BOB)
    assert r.status_code == 409 and "is rejected" in r.json()["detail"]


def test_activating_v2_supersedes_v1_with_audited_hashes(client, network):
    v1, v2 = _versions(network, 2)
    for n in (v1, v2):
        _approve(client, n)
    assert client.post(f"{BASE}/{v1}/activate", headers=BOB).status_code == 200
    r = client.post(f"{BASE}/{v2}/activate", json={"reason": "new shift"}, headers=BOB)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["version"]["status"] == "active" and body["superseded"]["number"] == v1
    assert _status(client, v1) == "superseded"
    active = client.get(f"{BASE}/active")
    assert active.json()["number"] == v2 and active.json()["activated_by"] == "bob"
    with unit_of_work() as db:
        assert db.scalar(select(func.count()).select_from(CalibrationVersion)
                         .where(CalibrationVersion.status == "active")) == 1
        v1_row = db.scalar(select(CalibrationVersion).where(CalibrationVersion.number == v1))
        ev = db.scalars(select(AuditEvent).where(AuditEvent.subject_id == v1_row.id)
                        .order_by(AuditEvent.seq)).all()
        assert [e.action for e in ev] == ["version.created", "version.approved",
                                          "version.activated", "version.superseded"]
        for e, (before, after) in zip(ev[1:], [("candidate", "approved"),
                                               ("approved", "active"),
                                               ("active", "superseded")], strict=True):
            assert e.before_sha256 == state_hash(v1_row, before)
            assert e.after_sha256 == state_hash(v1_row, after)
            assert e.actor == "bob"
        assert ev[3].details["superseded_by"] == v2
    # roll back to v1 (it was approved): v2 is superseded in turn
    assert client.post(f"{BASE}/{v1}/activate", headers=BOB).json()["superseded"]["number"] \
        == v2


def test_concurrent_activations_leave_exactly_one_active(env):
    from tests.service.test_registry_support import make_network

    net = make_network()
    numbers = _versions(net, 8)
    bob = Actor("bob", frozenset({"reviewer"}))
    with unit_of_work() as db:
        for n in numbers:
            lifecycle.approve(db, net, n, bob, MEANING["meaning"])
    barrier = threading.Barrier(len(numbers))
    errors: list[BaseException] = []

    def activate(n: int) -> None:
        try:
            with unit_of_work() as db:
                barrier.wait(timeout=30)
                lifecycle.activate(db, net, n, bob)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=activate, args=(n,)) for n in numbers]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors
    with unit_of_work() as db:
        statuses = db.scalars(select(CalibrationVersion.status)).all()
        assert sorted(statuses) == ["active"] + ["superseded"] * (len(numbers) - 1)
        acts = db.scalars(select(AuditEvent).where(AuditEvent.action.in_(
            ["version.activated", "version.superseded"])).order_by(AuditEvent.seq)).all()
        # each activation after the first superseded the one active just before it
        assert [e.action for e in acts].count("version.superseded") == len(numbers) - 1


def test_database_allows_only_one_active_version(env):
    from tests.service.test_registry_support import make_network

    net = make_network()
    numbers = _versions(net, 2)
    bob = Actor("bob", frozenset({"reviewer"}))
    with unit_of_work() as db:
        for n in numbers:
            lifecycle.approve(db, net, n, bob, MEANING["meaning"])
    sql = text("UPDATE calibration_versions SET status = 'active' WHERE number = :n")
    with unit_of_work() as db:
        db.execute(sql, {"n": numbers[0]})
    with pytest.raises(Exception, match=r"(?i)unique|duplicate"), unit_of_work() as db:
        db.execute(sql, {"n": numbers[1]})  # bypassing the use case: the index refuses


def test_reject_retire_and_if_match(client, network):
    v1, v2, v3 = _versions(network, 3)
    etag = client.get(f"{BASE}/{v1}").headers["ETag"]
    _approve(client, v1)
    r = client.post(f"{BASE}/{v1}/activate", headers={**BOB, "If-Match": etag})  # stale
    assert r.status_code == 412
    etag = client.get(f"{BASE}/{v1}").headers["ETag"]
    assert client.post(f"{BASE}/{v1}/activate", headers={**BOB, "If-Match": etag}
                       ).status_code == 200
    r = client.post(f"{BASE}/{v2}/reject", json={"reason": "station B3 bumped"}, headers=BOB)
    assert r.json()["version"]["status"] == "rejected"
    assert r.json()["version"]["status_reason"] == "station B3 bumped"
    assert client.post(f"{BASE}/{v2}/retire", json={"reason": "x" * 5}, headers=BOB
                       ).status_code == 409
    r = client.post(f"{BASE}/{v1}/retire", json={"reason": "tracker serviced"}, headers=BOB)
    assert r.json()["version"]["status"] == "retired"
    assert client.get(f"{BASE}/active").status_code == 404  # none active any more
    assert client.post(f"{BASE}/{v3}/retire", json={"reason": "never used"}, headers=BOB
                       ).status_code == 409  # a candidate is rejected, not retired
    assert client.post(f"{BASE}/99/approve", json=MEANING, headers=BOB).status_code == 404
    assert client.get("/v1/networks/nope/versions/1").status_code == 404


def test_history_filters_pagination_and_etag(client, network):
    numbers = _versions(network, 5)
    _approve(client, numbers[1])
    r = client.get(BASE, params={"limit": 2})
    page = r.json()
    assert [v["number"] for v in page["items"]] == [1, 2] and page["next_cursor"]
    rest = client.get(BASE, params={"limit": 10, "cursor": page["next_cursor"]}).json()
    assert [v["number"] for v in rest["items"]] == [3, 4, 5] and rest["next_cursor"] is None
    approved = client.get(BASE, params={"status": "approved"}).json()["items"]
    assert [v["number"] for v in approved] == [2]
    assert client.get(BASE, params={"kind": "wmps.orientation"}).json()["items"] == []
    assert client.get(BASE, params={"status": "bogus"}).status_code == 422
    for bad in ("2", "WzJd" * 3, "W3siYSI6MX1d", "WzkyMjMzNzIwMzY4NTQ3NzU4MDhd"):  # 2**63
        r = client.get(BASE, params={"cursor": bad})
        assert r.status_code == 422 and r.json()["errors"][0]["reason"] == "bad_cursor", bad
    r = client.get(f"{BASE}/3")
    assert r.status_code == 200 and "matrix" not in json.dumps(r.json()["covariance"])
    etag = r.headers["ETag"]
    assert etag == f'"{r.json()["state_sha256"]}"'
    assert client.get(f"{BASE}/3", headers={"If-None-Match": etag}).status_code == 304
    _approve(client, 3)  # the representation changed: a new ETag
    assert client.get(f"{BASE}/3", headers={"If-None-Match": etag}).status_code == 200


def test_covariance_only_when_asked(client, network):
    (n,) = _versions(network, 1)
    cov = plausible_covariance(np.random.default_rng(7))
    r = client.get(f"{BASE}/{n}/covariance")
    body = r.json()
    assert body["shape"] == [9, 9] and body["parameter_names"][0] == "x2"
    np.testing.assert_array_equal(np.array(body["matrix"]), cov)
    raw = client.get(f"{BASE}/{n}/covariance", headers={"Accept": "application/octet-stream"})
    assert raw.headers["X-Covariance-Shape"] == "9,9"
    assert hashlib.sha256(raw.content).hexdigest() == body["sha256"]
    np.testing.assert_array_equal(np.frombuffer(raw.content, "<f8").reshape(9, 9), cov)


def test_record_json_has_everything_and_the_chain_head(client, network):
    (n,) = _versions(network, 1)
    _approve(client, n)
    client.post(f"{BASE}/{n}/activate", headers=BOB)
    r = client.get(f"{BASE}/{n}/record.json")
    assert r.status_code == 200 and "attachment" in r.headers["Content-Disposition"]
    rec = r.json()
    assert rec["version"]["number"] == n and rec["approval"]["approved_by"] == "bob"
    assert rec["approval"]["meaning"] == MEANING["meaning"]
    assert len(rec["covariance"]["matrix"]) == 9
    assert [e["action"] for e in rec["audit"]["events"]] == [
        "version.created", "version.approved", "version.activated"]
    verify = client.get("/v1/audit/verify", headers=AUDITOR).json()
    assert rec["audit"]["chain_head"]["hash"] == verify["head_hash"]
    assert rec["audit"]["verification"]["valid"] and rec["integrity"]["content_problems"] == []
    body = {k: v for k, v in rec.items() if k not in ("record_sha256", "generated_at")}
    canon = json.dumps(body, sort_keys=True, separators=(",", ":"))
    assert hashlib.sha256(canon.encode()).hexdigest() == rec["record_sha256"]


def test_readable_report_is_served_only_when_stored(client, network):
    from service.db.models import Artifact

    (n,) = _versions(network, 1)
    r = client.get(f"{BASE}/{n}/report.html")  # never rendered in the request
    assert r.status_code == 404 and r.headers["content-type"].startswith("application/problem")
    with unit_of_work() as db:
        v = db.scalar(select(CalibrationVersion).where(CalibrationVersion.number == n))
        db.add(Artifact(calibration_version_id=v.id, name="report.pdf",
                        media_type="application/pdf", content=b"%PDF-1.7 stored",
                        sha256=hashlib.sha256(b"%PDF-1.7 stored").hexdigest()))
    r = client.get(f"{BASE}/{n}/report.pdf")
    assert r.status_code == 200 and r.content == b"%PDF-1.7 stored"
    docs = client.get(f"{BASE}/{n}/record.json").json()["documents"]
    assert [d["name"] for d in docs] == ["report.pdf"]
    assert client.get(f"{BASE}/{n}/report.docx").status_code in (404, 422)
