"""record.json of an immutable version: the same bytes (but generated_at) and ETag on every
GET until the version or its events change, and a verification whose cost does not grow
with the rest of the audit chain."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from service.audit import chain
from tests.service.test_registry_support import (
    NOMINAL_STATIONS,
    add_version,
    calibration_from,
    make_network,
    plausible_covariance,
)
from tests.support.tamper import tamper

BASE = "/v1/networks/cell-1/versions"
BOB = {"X-Actor": "bob", "X-Roles": "reviewer"}
AUDITOR = {"X-Actor": "audrey", "X-Roles": "auditor"}
MEANING = {"meaning": "reviewed residuals and uncertainties; approved for production use"}


def _version(network: str) -> int:
    cov = plausible_covariance(np.random.default_rng(7))
    return add_version(network, calibration_from(NOMINAL_STATIONS, cov))


def _unrelated_events(k: int) -> None:
    """k networks, each with a version: 2 k audit events that are not about cell-1."""
    for i in range(k):
        _version(make_network(f"other-{i}"))


def _get(client, n: int):
    r = client.get(f"{BASE}/{n}/record.json")
    assert r.status_code == 200, r.text
    return r, r.json()


@pytest.fixture
def hashed(monkeypatch) -> list[int]:
    """Counts the audit events re-hashed (the chain's and the record's canonical form)."""
    calls: list[int] = []

    def counting(ev):
        calls.append(int(ev.seq))
        return real(ev)

    real = chain.canonical_event
    monkeypatch.setattr(chain, "canonical_event", counting)
    return calls


def test_two_gets_give_the_same_etag_and_bytes_but_generated_at(client, network):
    n = _version(network)
    (r1, rec1), (r2, rec2) = _get(client, n), _get(client, n)
    assert r1.headers["ETag"] == r2.headers["ETag"] == f'"{rec1["record_sha256"]}"'
    strip = [r.content.replace(rec["generated_at"].encode(), b"")
             for r, rec in ((r1, rec1), (r2, rec2))]
    assert strip[0] == strip[1]
    # the hash covers everything but itself and generated_at (recomputed independently)
    body = {k: v for k, v in rec1.items() if k not in ("record_sha256", "generated_at")}
    canon = json.dumps(body, sort_keys=True, separators=(",", ":"))
    assert hashlib.sha256(canon.encode()).hexdigest() == rec1["record_sha256"]
    # the record anchors to its own newest event: the chain's head right after it
    last = rec1["audit"]["events"][-1]
    assert rec1["audit"]["chain_head"]["seq"] == last["seq"]
    assert rec1["audit"]["chain_head"]["hash"] == last["hash"]
    assert rec1["audit"]["verification"]["valid"]


def test_unrelated_events_keep_it_a_transition_changes_it(client, network):
    n = _version(network)
    etag = _get(client, n)[0].headers["ETag"]
    head_before = client.get("/v1/audit/verify", headers=AUDITOR).json()["head_hash"]
    _unrelated_events(3)
    assert client.get("/v1/audit/verify", headers=AUDITOR).json()["head_hash"] != head_before
    r, rec = _get(client, n)
    assert r.headers["ETag"] == etag  # the chain moved on, the record did not
    assert client.post(f"{BASE}/{n}/approve", json=MEANING, headers=BOB).status_code == 200
    r, rec = _get(client, n)
    assert r.headers["ETag"] != etag and rec["version"]["status"] == "approved"
    assert rec["audit"]["events"][-1]["action"] == "version.approved"
    assert rec["audit"]["chain_head"]["hash"] == rec["audit"]["events"][-1]["hash"]
    assert _get(client, n)[0].headers["ETag"] == r.headers["ETag"]


def test_record_hashes_only_its_own_events(client, network, hashed):
    n = _version(network)
    hashed.clear()
    rec = _get(client, n)[1]
    own = [e["seq"] for e in rec["audit"]["events"]]
    assert sorted(hashed) == sorted(own) and rec["audit"]["verification"]["events"] == len(own)
    _unrelated_events(10)  # 20 more events in the chain
    hashed.clear()
    rec = _get(client, n)[1]
    assert sorted(hashed) == sorted(own), "the record re-hashed events it does not carry"
    # the whole chain is still verified where it is asked for
    hashed.clear()
    full = client.get("/v1/audit/verify", headers=AUDITOR).json()
    assert full["valid"] and len(hashed) >= full["events"] >= len(own) + 20


def test_record_verification_catches_its_own_events_and_names_the_full_check(client, network):
    n = _version(network)
    _unrelated_events(1)
    rec = _get(client, n)[1]
    own = rec["audit"]["events"][0]["seq"]
    seqs = {e["seq"] for e in rec["audit"]["events"]}
    other = next(s for s in range(1, 100) if s not in seqs and s - 1 not in seqs
                 and s + 1 not in seqs)
    # an unrelated event changed: outside this record's scope, caught by the full check
    tamper("audit_events", "UPDATE audit_events SET actor = 'mallory' WHERE seq = :s", s=other)
    rec = _get(client, n)[1]
    assert rec["audit"]["verification"]["valid"]
    assert rec["audit"]["verification"]["full_verification"] == "/v1/audit/verify"
    assert not client.get("/v1/audit/verify", headers=AUDITOR).json()["valid"]
    # one of its own events changed: the record says so
    tamper("audit_events", "UPDATE audit_events SET actor = 'mallory' WHERE seq = :s", s=own)
    ver = _get(client, n)[1]["audit"]["verification"]
    assert not ver["valid"] and ver["keyed"]
    assert f"event {own}: content does not match its hash" in ver["problems"]


def test_record_verification_refuses_a_rewritten_unkeyed_link(client, network):
    """Whoever can write the database but lacks the key can still compute a SHA-256 link:
    an own event rewritten that way, its successor re-linked, is a downgrade after the
    keyed event before it."""
    from service.db.engine import unit_of_work
    from service.db.models import AuditEvent

    n = _version(network)
    _unrelated_events(1)  # the version.created event gets a successor
    rec = _get(client, n)[1]
    own = next(e["seq"] for e in rec["audit"]["events"] if e["action"] == "version.created")
    with unit_of_work() as db:
        ev = db.get(AuditEvent, own)
        db.expunge(ev)
    ev.actor = "mallory"
    forged = chain.sha256_link(ev.prev_hash, chain.canonical_event(ev))
    tamper("audit_events", "UPDATE audit_events SET actor = 'mallory', hash = :h WHERE seq = :s",
           h=forged, s=own)
    tamper("audit_events", "UPDATE audit_events SET prev_hash = :h WHERE seq = :s",
           h=forged, s=own + 1)
    ver = _get(client, n)[1]["audit"]["verification"]
    assert not ver["valid"]
    assert f"event {own}: unkeyed SHA-256 link after a keyed event: a forgery" in ver["problems"]
