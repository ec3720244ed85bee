"""The audit log: lifecycle events, listing, and tamper evidence (trigger + hash chain)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import text

from service.cli import main as cli
from service.db.engine import unit_of_work
from service.registry import lifecycle
from service.security import Actor
from tests.service.test_registry_support import (
    NOMINAL_STATIONS,
    add_version,
    calibration_from,
)
from tests.support.tamper import tamper

AUDITOR = {"X-Actor": "audrey", "X-Roles": "auditor"}
BOB = Actor("bob", frozenset({"reviewer"}))


def lifecycle_history(network: str) -> None:
    """3 versions created; 1 approved and activated by bob, 2 rejected (6 events)."""
    for _ in range(3):
        add_version(network, calibration_from(NOMINAL_STATIONS, np.eye(9) * 1e-4))
    with unit_of_work() as db:
        lifecycle.approve(db, network, 1, BOB, "reviewed; approved for production use")
        lifecycle.activate(db, network, 1, BOB)
        lifecycle.reject(db, network, 2, BOB, "outliers at B3")


@pytest.fixture
def history(client, network) -> str:
    """network.created + the :func:`lifecycle_history` (7 events)."""
    lifecycle_history(network)
    return network


def _tamper(sql: str, **params) -> None:
    """Run ``sql`` on audit_events around its guards (what an intruder with database
    superuser rights could do)."""
    tamper("audit_events", sql, **params)


def cli_json(capsys) -> dict:
    """The JSON document a command printed (log lines may share stdout)."""
    out = capsys.readouterr().out
    start = 0 if out.startswith("{") else out.index("\n{") + 1
    return json.JSONDecoder().raw_decode(out[start:])[0]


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
    assert cli_json(capsys)["head_hash"] == r["head_hash"]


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
    assert not cli_json(capsys)["valid"]


def test_rehashing_a_changed_row_still_breaks_the_next_link(client, history):
    """Even with the audit key: one event re-keyed no longer matches its successor's link."""
    from service.audit.chain import canonical_event, hmac_link
    from service.audit.settings import load_key
    from service.db.models import AuditEvent

    with unit_of_work() as db:
        ev = db.get(AuditEvent, 4)
        db.expunge(ev)
    ev.details = {**ev.details, "number": 99}
    _tamper("UPDATE audit_events SET details = :d, hash = :h WHERE seq = 4",
            d=json.dumps(ev.details), h=hmac_link(load_key(), ev.prev_hash, canonical_event(ev)))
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


def test_version_content_tampering_is_detected(client, history, capsys):
    assert client.get("/v1/audit/verify", params={"versions": True}, headers=AUDITOR).json()[
        "versions_checked"] == 3
    tamper("calibration_versions",
           "UPDATE calibration_versions SET variance_factor = 0.5 WHERE number = 2")
    assert client.get("/v1/audit/verify",
                      headers=AUDITOR).json()["valid"]  # the chain itself is intact
    r = client.get("/v1/audit/verify", params={"versions": True}, headers=AUDITOR).json()
    assert not r["valid"]
    assert r["problems"] == [f"version {history} #2: stored content does not match "
                             "content_sha256"]
    assert cli(["audit-verify", "--versions"]) == 1
    capsys.readouterr()
