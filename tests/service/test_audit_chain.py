"""The audit log: lifecycle events, listing, and tamper evidence (trigger + hash chain)."""

from __future__ import annotations

import json
import uuid

import numpy as np
import pytest
from sqlalchemy import text

from service.cli import main as cli
from service.db.engine import get_engine, unit_of_work
from service.registry import lifecycle
from service.security import Actor
from tests.service.test_registry_support import (
    NOMINAL_STATIONS,
    add_version,
    calibration_from,
)

AUDITOR = {"X-Actor": "audrey", "X-Roles": "auditor"}
BOB = Actor("bob", frozenset({"reviewer"}))
_SQLITE_GUARDS = {
    verb: f"CREATE TRIGGER audit_events_no_{verb.lower()} BEFORE {verb} ON audit_events "
          "BEGIN SELECT RAISE(ABORT, 'audit_events is append-only'); END"
    for verb in ("UPDATE", "DELETE")}


@pytest.fixture
def history(client, network) -> str:
    """network.created + 3 versions created, one approved, activated, one rejected."""
    for _ in range(3):
        add_version(network, calibration_from(NOMINAL_STATIONS, np.eye(9) * 1e-4))
    with unit_of_work() as db:
        lifecycle.approve(db, network, 1, BOB, "reviewed; approved for production use")
        lifecycle.activate(db, network, 1, BOB)
        lifecycle.reject(db, network, 2, BOB, "outliers at B3")
    return network


def _tamper(sql: str, **params) -> None:
    """Run ``sql`` on audit_events around the append-only trigger (what an intruder with
    database superuser rights could do)."""
    eng = get_engine()
    with eng.begin() as c:
        if eng.dialect.name == "postgresql":
            c.execute(text("SET LOCAL session_replication_role = replica"))
            c.execute(text(sql), params)
        else:
            for verb in _SQLITE_GUARDS:
                c.execute(text(f"DROP TRIGGER audit_events_no_{verb.lower()}"))
            c.execute(text(sql), params)
            for ddl in _SQLITE_GUARDS.values():
                c.execute(text(ddl))


def test_lifecycle_events_are_listed_with_filters_and_cursor(client, history):
    items = client.get("/v1/audit/events", params={"network_id": history},
                       headers=AUDITOR).json()["items"]
    assert [e["action"] for e in items] == [
        "network.created", "version.created", "version.created", "version.created",
        "version.approved", "version.activated", "version.rejected"]
    assert all(e["actor"] and e["at"] and e["hash"] for e in items)
    assert [e["seq"] for e in items] == sorted(e["seq"] for e in items)
    v2 = client.get(f"/v1/networks/{history}/versions/2").json()
    mine = client.get("/v1/audit/events", params={"subject_id": v2["id"]},
                      headers=AUDITOR).json()["items"]
    assert [e["action"] for e in mine] == ["version.created", "version.rejected"]
    assert mine[-1]["after_sha256"] == v2["state_sha256"]
    assert mine[-1]["details"]["reason"] == "outliers at B3"
    page = client.get("/v1/audit/events", params={"limit": 3}, headers=AUDITOR).json()
    nxt = client.get("/v1/audit/events", params={"limit": 100, "cursor": page["next_cursor"]},
                     headers=AUDITOR)
    assert [e["seq"] for e in page["items"] + nxt.json()["items"]] == [e["seq"] for e in items]
    assert client.get("/v1/audit/events", params={"action": "version.approved"},
                      headers=AUDITOR).json()["items"][0]["actor"] == "bob"


def test_untouched_chain_verifies(client, history, capsys):
    r = client.get("/v1/audit/verify", headers=AUDITOR).json()
    assert r == {"valid": True, "events": 7, "head_hash": r["head_hash"], "problems": [],
                 "versions_checked": None}
    assert cli(["audit-verify"]) == 0
    assert json.loads(capsys.readouterr().out)["head_hash"] == r["head_hash"]


@pytest.mark.parametrize("verb", ["UPDATE", "DELETE"])
def test_trigger_refuses_plain_update_and_delete(client, history, verb):
    sql = {"UPDATE": "UPDATE audit_events SET actor = 'mallory' WHERE seq = 3",
           "DELETE": "DELETE FROM audit_events WHERE seq = 3"}[verb]
    with pytest.raises(Exception, match="append-only"), unit_of_work() as db:
        db.execute(text(sql))
    assert client.get("/v1/audit/verify", headers=AUDITOR).json()["valid"]


def test_changing_one_row_is_detected(client, history, capsys):
    _tamper("UPDATE audit_events SET actor = 'mallory' WHERE seq = 5")
    r = client.get("/v1/audit/verify", headers=AUDITOR).json()
    assert not r["valid"]
    assert "event 5: content does not match its hash" in r["problems"]
    assert cli(["audit-verify"]) == 1
    assert not json.loads(capsys.readouterr().out)["valid"]


def test_rehashing_a_changed_row_still_breaks_the_next_link(client, history):
    from service.audit.chain import _link
    from service.db.models import AuditEvent

    with unit_of_work() as db:
        ev = db.get(AuditEvent, 4)
        db.expunge(ev)
    ev.details = {**ev.details, "number": 99}
    _tamper("UPDATE audit_events SET details = :d, hash = :h WHERE seq = 4",
            d=json.dumps(ev.details), h=_link(ev.prev_hash, ev))
    problems = client.get("/v1/audit/verify", headers=AUDITOR).json()["problems"]
    assert "event 5: link to the previous event is broken" in problems


def test_deleting_one_row_is_detected(client, history):
    _tamper("DELETE FROM audit_events WHERE seq = 4")
    r = client.get("/v1/audit/verify", headers=AUDITOR).json()
    assert not r["valid"] and r["events"] == 6
    assert "events 4..4 are missing" in r["problems"]


def test_truncating_the_tail_is_detected(client, history):
    _tamper("DELETE FROM audit_events WHERE seq = 7")
    r = client.get("/v1/audit/verify", headers=AUDITOR).json()
    assert not r["valid"] and any("chain head says event 7" in p for p in r["problems"])


def test_postgres_application_role_cannot_change_or_bypass(client, history):
    eng = get_engine()
    if eng.dialect.name != "postgresql":
        pytest.skip("PostgreSQL roles only")
    role = f"lvmcal_app_{uuid.uuid4().hex[:8]}"
    with eng.begin() as c:
        c.execute(text(f"CREATE ROLE {role} NOLOGIN"))
        c.execute(text(f"GRANT SELECT, INSERT, UPDATE, DELETE ON audit_events TO {role}"))
    try:
        for sql in ("UPDATE audit_events SET actor = 'mallory' WHERE seq = 2",
                    "DELETE FROM audit_events WHERE seq = 2"):
            with pytest.raises(Exception, match="append-only"), eng.begin() as c:
                c.execute(text(f"SET LOCAL ROLE {role}"))
                c.execute(text(sql))
        with pytest.raises(Exception, match=r"(?i)permission denied"), eng.begin() as c:
            c.execute(text(f"SET LOCAL ROLE {role}"))
            c.execute(text("SET LOCAL session_replication_role = replica"))
    finally:
        with eng.begin() as c:
            c.execute(text(f"REVOKE ALL ON audit_events FROM {role}"))
            c.execute(text(f"DROP ROLE {role}"))
    assert client.get("/v1/audit/verify", headers=AUDITOR).json()["valid"]


def _tamper_versions(sql: str) -> None:
    """Change calibration_versions around its guard triggers (superuser-style)."""
    import importlib.util

    from tests.conftest import ROOT

    eng = get_engine()
    with eng.begin() as c:
        if eng.dialect.name == "postgresql":
            c.execute(text("SET LOCAL session_replication_role = replica"))
            c.execute(text(sql))
            return
        spec = importlib.util.spec_from_file_location(
            "m0002", ROOT / "migrations" / "versions" / "0002_version_lifecycle.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        for name in mod._SQLITE_TRIGGERS:
            c.execute(text(f"DROP TRIGGER calibration_versions_{name}"))
        c.execute(text(sql))
        for ddl in mod._sqlite_guards():
            c.execute(text(ddl))


def test_version_content_tampering_is_detected(client, history, capsys):
    assert client.get("/v1/audit/verify", params={"versions": True}, headers=AUDITOR).json()[
        "versions_checked"] == 3
    _tamper_versions("UPDATE calibration_versions SET variance_factor = 0.5 WHERE number = 2")
    assert client.get("/v1/audit/verify",
                      headers=AUDITOR).json()["valid"]  # the chain itself is intact
    r = client.get("/v1/audit/verify", params={"versions": True}, headers=AUDITOR).json()
    assert not r["valid"]
    assert r["problems"] == [f"version {history} #2: stored content does not match "
                             "content_sha256"]
    assert cli(["audit-verify", "--versions"]) == 1
    capsys.readouterr()
