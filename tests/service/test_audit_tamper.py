"""Issue 13: the audit trail survives its database owner.

Every tampering case runs on SQLite and, with ``LVMCAL_TEST_DATABASE_URL``, on PostgreSQL.
First what the guards refuse outright (the table owner, triggers on; the application role,
which cannot switch them off); then, for an intruder who got around the guards (superuser:
triggers dropped / replica role), that ``GET /v1/audit/verify`` says invalid, with a
problem naming what was done. An untouched history verifies valid.
"""

from __future__ import annotations

import json
import uuid

import numpy as np
import pytest
from sqlalchemy import create_engine, select, text

from service.audit import checkpoint
from service.audit.chain import GENESIS, canonical_event, hmac_link, sha256_link, verify_chain
from service.audit.settings import AuditKey, AuditKeyError, load_key
from service.db.engine import get_engine, reset_engine, unit_of_work
from service.db.models import AuditEvent, AuditHead, utcnow
from service.registry import lifecycle
from service.settings import get_settings
from tests.service.test_audit_chain import AUDITOR, BOB, lifecycle_history
from tests.service.test_registry_support import NOMINAL_STATIONS, add_version, calibration_from
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload
from tests.support.tamper import tamper

WRONG_KEY = AuditKey.from_secret(b"mallory's own key, not the one!!", "mallory")
CHAIN = ("audit_events", "audit_head")


def _pg() -> bool:
    return get_engine().dialect.name == "postgresql"


@pytest.fixture
def history(client, network) -> dict:
    """network.created; an upload (session.uploaded, its job queued); versions 1-3 created;
    1 approved and activated by bob, 2 rejected; a checkpoint of the head (as a QA report
    takes one). 8 events: 1 network, 2 upload, 3-5 versions created, 6 approved,
    7 activated, 8 rejected."""
    rng = np.random.default_rng(13)
    st, home, targets = selfcal_truth(rng)
    up = client.post("/v1/sessions", json=selfcal_upload(
        network, relative_lengths(st, home, targets, 0.001, rng), 0.001, nominal=st))
    assert up.status_code == 202, up.text
    lifecycle_history(network)
    with unit_of_work() as db:
        cp = checkpoint.report_head(db)
    assert cp["available"] and cp["seq"] == 8 and cp["checkpoint"]["signature"]
    return {"network": network, "job": up.json()["job"]["id"], "head": cp}


def _verify(client) -> dict:
    r = client.get("/v1/audit/verify", headers=AUDITOR)
    assert r.status_code == 200, r.text
    return r.json()


def _invalid(client, *needles: str) -> list[str]:
    """Verification is invalid and each needle is in one of its problems."""
    r = _verify(client)
    assert not r["valid"], r
    for needle in needles:
        assert any(needle in p for p in r["problems"]), (needle, r["problems"])
    return r["problems"]


def _events() -> list[AuditEvent]:
    with unit_of_work() as db:
        rows = list(db.scalars(select(AuditEvent).order_by(AuditEvent.seq)))
        db.expunge_all()
    return rows


def _relink(events: list[AuditEvent], link, start: int) -> list:
    """Statements that store ``events`` re-linked with ``link(prev, canonical)`` from seq
    ``start`` on, and the head moved to the last: what hides an edit from a plain re-hash."""
    stmts, prev = [], GENESIS
    for ev in events:
        if ev.seq >= start:
            ev.prev_hash, ev.hash = prev, link(prev, canonical_event(ev))
            stmts.append(("UPDATE audit_events SET actor = :a, details = :d, prev_hash = :p, "
                          "hash = :h WHERE seq = :s", {"a": ev.actor, "p": ev.prev_hash,
                                                       "d": json.dumps(ev.details),
                                                       "h": ev.hash, "s": ev.seq}))
        prev = ev.hash
    last = events[-1]
    stmts.append(("UPDATE audit_head SET seq = :s, hash = :h WHERE id = 1",
                  {"s": last.seq, "h": last.hash}))
    return stmts


def _insert(ev: AuditEvent) -> tuple[str, dict]:
    return ("INSERT INTO audit_events (seq, at, actor, action, subject_type, subject_id, "
            "network_id, details, prev_hash, hash) VALUES (:seq, :at, :actor, :action, "
            ":stype, :sid, :net, :details, :prev, :hash)",
            {"seq": ev.seq, "at": ev.at, "actor": ev.actor, "action": ev.action,
             "stype": ev.subject_type, "sid": ev.subject_id, "net": ev.network_id,
             "details": json.dumps(ev.details), "prev": ev.prev_hash, "hash": ev.hash})


def _version_id(number: int) -> str:
    with unit_of_work() as db:
        return db.scalar(text("SELECT id FROM calibration_versions WHERE number = :n"),
                         {"n": number})


# ----------------------------------------------------------------------- untouched
def test_untouched_history_verifies_valid_and_keyed(client, history):
    r = _verify(client)
    assert r["valid"] and r["problems"] == [] and r["events"] == 8, r
    with unit_of_work() as db:
        res = verify_chain(db)
    assert res.valid and res.keyed_events == 8 and res.key_id == load_key().key_id
    assert res.checkpoints == 1
    assert res.records == {"networks": 1, "sessions": 1, "jobs": 1, "versions": 3}
    ev = _events()[-1]  # HMAC with the derived chain key, not plain SHA-256
    assert ev.hash == hmac_link(load_key(), ev.prev_hash, canonical_event(ev))
    assert ev.hash != sha256_link(ev.prev_hash, canonical_event(ev))


def test_a_verifier_without_the_key_cannot_say_valid(client, history):
    with unit_of_work() as db:
        res = verify_chain(db, key=None)
    assert not res.valid and res.key_id is None
    assert any("8 keyed events (from event 1) cannot be checked without the audit key" in p
               for p in res.problems)
    assert any("signature cannot be checked without the audit key" in p for p in res.problems)


# ----------------------------------------------------------- refused by the guards
def test_the_owner_cannot_truncate_or_reset_the_head(client, history):
    """The issue's attack, as the table owner with the triggers on (here: superuser)."""
    if _pg():
        for table in ("audit_events", "audit_head", "calibration_versions", "sessions",
                      "jobs", "results", "networks", "api_keys"):
            with pytest.raises(Exception, match="TRUNCATE refused"), unit_of_work() as db:
                db.execute(text(f"TRUNCATE {table} CASCADE"))
    else:  # SQLite has no TRUNCATE; DELETE without WHERE fires the row triggers
        for table in ("audit_events", "calibration_versions", "sessions", "jobs",
                      "networks"):
            with pytest.raises(Exception, match=r"append-only|permanent|verbatim"), \
                    unit_of_work() as db:
                db.execute(text(f"DELETE FROM {table}"))
    refused = {
        f"UPDATE audit_head SET seq = 0, hash = '{GENESIS}'": "moves only one event forward",
        "UPDATE audit_head SET seq = 7, hash = (SELECT hash FROM audit_events WHERE seq = 7)":
            "moves only one event forward",
        "UPDATE audit_head SET seq = 9, hash = 'f' || substr(hash, 2)":
            "moves only one event forward",
        "DELETE FROM audit_head": "DELETE refused",
        f"INSERT INTO audit_head (id, seq, hash) VALUES (2, 0, '{GENESIS}')": "one row",
    }
    for sql, message in refused.items():
        with pytest.raises(Exception, match=message), unit_of_work() as db:
            db.execute(text(sql))
    forged = AuditEvent(seq=12, at=utcnow(), actor="mallory", action="network.created",
                        subject_type="network", subject_id="cell-1", network_id="cell-1",
                        details={}, prev_hash=GENESIS, hash="e" * 64)
    with pytest.raises(Exception, match="appended after the chain head only"), \
            unit_of_work() as db:
        db.execute(text(_insert(forged)[0]), _insert(forged)[1])
    assert _verify(client)["valid"]


def test_application_role_cannot_delete_truncate_disable_or_rewind(client, history,
                                                                   monkeypatch):
    """A fresh login role with the grants migration 0008 gives ``lvmcal_app``: it runs the
    service, and everything that would let it rewrite history is refused."""
    if not _pg():
        pytest.skip("PostgreSQL roles only")
    import importlib.util

    from tests.conftest import ROOT

    spec = importlib.util.spec_from_file_location(
        "m0008", ROOT / "migrations" / "versions" / "0008_audit_hardening.py")
    m0008 = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m0008)
    role = f"lvmcal_app_{uuid.uuid4().hex[:8]}"
    with get_engine().begin() as c:
        c.execute(text(f"CREATE ROLE {role} LOGIN NOSUPERUSER NOCREATEROLE NOCREATEDB"))
        for stmt in m0008.app_role_grants(role):
            c.execute(text(stmt))
    admin_url = get_settings().sqlalchemy_url
    app_url = admin_url.replace("://postgres@", f"://{role}@", 1)
    app = create_engine(app_url)
    try:
        refused = {
            "TRUNCATE audit_events": "permission denied",
            "TRUNCATE calibration_versions CASCADE": "permission denied",
            "DELETE FROM audit_events WHERE seq = 2": "permission denied",
            "DELETE FROM jobs": "permission denied",
            "DELETE FROM audit_head": "permission denied",
            "UPDATE audit_events SET actor = 'mallory' WHERE seq = 2": "permission denied",
            "ALTER TABLE audit_events DISABLE TRIGGER ALL": "must be owner",
            "ALTER TABLE audit_head DISABLE TRIGGER audit_head_guard": "must be owner",
            "DROP TRIGGER audit_head_guard ON audit_head": "must be owner",
            "DROP FUNCTION audit_head_guard() CASCADE": "must be owner",
            "SET session_replication_role = replica": "permission denied",
            f"UPDATE audit_head SET seq = 0, hash = '{GENESIS}'": "moves only one event",
            "UPDATE audit_head SET seq = 7, hash = (SELECT hash FROM audit_events "
            "WHERE seq = 7)": "moves only one event",
            f"INSERT INTO audit_head (id, seq, hash) VALUES (2, 0, '{GENESIS}')":
                "permission denied",
        }
        for sql, message in refused.items():
            with pytest.raises(Exception, match=message), app.begin() as c:
                c.execute(text(sql))
        with app.connect() as c:
            assert c.execute(text("SELECT rolsuper FROM pg_roles WHERE rolname = "
                                  "current_user")).scalar() is False
            owners = set(c.execute(text(
                "SELECT tableowner FROM pg_tables WHERE schemaname = current_schema()"
            )).scalars())
            assert role not in owners and owners
        # ... and it is enough to run the service
        monkeypatch.setenv("LVMCAL_DATABASE_URL", app_url)
        get_settings.cache_clear()
        reset_engine()
        add_version(history["network"], calibration_from(NOMINAL_STATIONS, np.eye(9) * 1e-4))
        with unit_of_work() as db:
            lifecycle.approve(db, history["network"], 3, BOB, "approved for production use")
        assert _verify(client)["valid"]
    finally:
        app.dispose()
        reset_engine()
        with create_engine(admin_url).begin() as c:
            for stmt in m0008.app_role_revokes(role):
                c.execute(text(stmt))
            c.execute(text(f"DROP ROLE {role}"))


# ------------------------------------------------- around the guards: detected
def test_edited_row_is_detected(client, history):
    tamper("audit_events", "UPDATE audit_events SET actor = 'mallory' WHERE seq = 6")
    _invalid(client, "event 6: content does not match its hash",
             "approval recorded as by 'bob', its version.approved event (6) was signed by "
             "'mallory'")


def test_edit_with_later_hashes_recomputed_in_sha256_is_detected(client, history):
    events = _events()
    events[5].actor = "mallory"  # seq 6, version.approved
    tamper(CHAIN, _relink(events, sha256_link, start=6))
    _invalid(client, "event 6: unkeyed SHA-256 link after keyed events (the chain is keyed "
             "since event 1): a forgery",
             "event 8 now has hash",  # the report's checkpoint of event 8 ...
             "the history up to it was rewritten")


def test_edit_with_later_hashes_recomputed_with_another_key_is_detected(client, history):
    events = _events()
    events[5].details = {**events[5].details, "meaning": "approved (forged)"}
    tamper(CHAIN, _relink(events, lambda p, c: hmac_link(WRONG_KEY, p, c), start=6))
    problems = _invalid(client, *(f"event {s}: content does not match its hash"
                                  for s in (6, 7, 8)))
    assert any("history up to it was rewritten" in p for p in problems)


def test_the_whole_chain_rewritten_unkeyed_is_caught_by_the_checkpoint(client, history):
    """A downgrade from the genesis: every link plain SHA-256, self-consistent; only the
    checkpoint taken before (outside the database) can tell."""
    events = _events()
    events[5].actor = "mallory"
    tamper(CHAIN, _relink(events, sha256_link, start=1))
    _invalid(client, "event 8 now has hash", "the history up to it was rewritten")


def test_deleted_row_is_detected(client, history):
    tamper("audit_events", "DELETE FROM audit_events WHERE seq = 7")
    _invalid(client, "events 7..7 are missing", "event 8: link to the previous event is broken",
             "activation by 'bob' is recorded, but there is no version.activated event")


def test_inserted_row_is_detected(client, history):
    """A forged event after the head, the head moved onto it (what the guards allow only
    for a well-linked event): without the key its link is no MAC."""
    last, v3 = _events()[-1], _version_id(3)
    forged = AuditEvent(seq=9, at=utcnow(), actor="bob", action="version.approved",
                        subject_type="calibration_version", subject_id=v3,
                        network_id=history["network"], details={"number": 3},
                        prev_hash=last.hash)
    for link, needle in ((lambda p, c: hmac_link(WRONG_KEY, p, c),
                          "event 9: content does not match its hash"),
                         (sha256_link, "event 9: unkeyed SHA-256 link after keyed events")):
        forged.hash = link(last.hash, canonical_event(forged))
        tamper(CHAIN, [_insert(forged), ("UPDATE audit_head SET seq = 9, hash = :h",
                                         {"h": forged.hash})])
        _invalid(client, needle, f"version {history['network']} #3: status is candidate, its "
                 "events leave it approved")
        tamper(CHAIN, ["DELETE FROM audit_events WHERE seq = 9",
                       ("UPDATE audit_head SET seq = 8, hash = :h", {"h": last.hash})])


def test_truncated_events_with_the_head_reset_are_detected(client, history):
    """The issue's exact attack, around the guards: 0 events, head at the genesis."""
    tamper(CHAIN, ["DELETE FROM audit_events",
                   f"UPDATE audit_head SET seq = 0, hash = '{GENESIS}'"])
    r = _verify(client)
    assert not r["valid"] and r["events"] == 0
    net = history["network"]
    for needle in ("event 8 is no longer in the chain (the head is at event 0): the chain "
                   "was truncated or its head rewound",
                   f"network {net}: no network.created event",
                   "no session.uploaded event",
                   f"job {history['job']}: no session.uploaded event for its session",
                   f"version {net} #1: no version.created event",
                   f"version {net} #3: no version.created event"):
        assert any(needle in p for p in r["problems"]), (needle, r["problems"])


def test_rewound_head_is_detected(client, history):
    """The last two events removed and the head set back onto event 6: the rest of the
    chain is self-consistent; the checkpoint and the records disagree."""
    six = _events()[5]
    tamper(CHAIN, ["DELETE FROM audit_events WHERE seq > 6",
                   ("UPDATE audit_head SET seq = 6, hash = :h", {"h": six.hash})])
    _invalid(client, "event 8 is no longer in the chain (the head is at event 6)",
             f"version {history['network']} #1: status is active, its events leave it "
             "approved",
             f"version {history['network']} #2: status is rejected, its events leave it "
             "candidate")


def test_forged_reviewed_by_is_detected(client, history):
    net = history["network"]
    tamper("calibration_versions",
           "UPDATE calibration_versions SET reviewed_by = 'Rita' WHERE number = 1")
    _invalid(client, f"version {net} #1: approval recorded as by 'Rita', its version.approved "
             "event (6) was signed by 'bob'")


def test_forged_approval_without_its_event_is_detected(client, history):
    net = history["network"]
    tamper("calibration_versions",
           "UPDATE calibration_versions SET status = 'approved', reviewed_by = 'carol', "
           "reviewed_at = created_at, review_meaning = 'ok' WHERE number = 3")
    _invalid(client, f"version {net} #3: approval by 'carol' is recorded, but there is no "
             "version.approved event", f"version {net} #3: status is approved, its events "
             "leave it candidate")


def test_version_without_its_events_is_detected(client, history):
    """A version row inserted directly: the chain is intact, the version has no trail."""
    net = history["network"]
    cols = ("network_id, status, kind, parameters, parameter_names, datum, variance_factor, "
            "dof, residual_stats, covariance, covariance_shape, covariance_dtype, "
            "covariance_sha256, inputs, solver, content_sha256, created_by, created_at, "
            "qa_verdict, qa")
    tamper("calibration_versions",
           f"INSERT INTO calibration_versions (id, number, job_id, {cols}) SELECT :id, 9, "
           f"NULL, {cols} FROM calibration_versions WHERE number = 3", id=uuid.uuid4().hex)
    problems = _invalid(client, f"version {net} #9: no version.created event")
    assert not any("content does not match" in p for p in problems)


def test_job_without_its_events_is_detected(client, history):
    tamper("jobs", "UPDATE jobs SET status = 'succeeded' WHERE id = :j", j=history["job"])
    _invalid(client, f"job {history['job']}: status is succeeded, its last outcome event is "
             "none")


def test_altered_checkpoint_is_detected(client, history, tmp_path):
    from service.audit.settings import checkpoint_dir

    path = checkpoint_dir() / "checkpoint-000000000008.json"
    doc = json.loads(path.read_text())
    path.write_text(json.dumps({**doc, "seq": 3}))
    _invalid(client, "signature does not match (the checkpoint was altered)")
    path.write_text(json.dumps({**doc, "signature": hmac_link(WRONG_KEY, "", "")}))
    _invalid(client, "signature does not match")
    path.write_text(json.dumps(doc))
    assert _verify(client)["valid"]
    # a checkpoint written elsewhere (the CLI's --out) is checked when it is given
    other = tmp_path / "cp.json"
    with unit_of_work() as db:
        checkpoint.take(db, out=other, keep=False)
    tamper("audit_events", "DELETE FROM audit_events WHERE seq = 8")
    with unit_of_work() as db:
        res = verify_chain(db, checkpoints=[checkpoint.Checkpoint.read(other)])
    assert any(f"checkpoint {other} (event 8" in p for p in res.problems)


# ------------------------------------------------------------ keying and the key
def test_events_written_before_keying_keep_their_sha256_links(client):
    """A chain started unkeyed (before migration 0008), continued keyed: valid; an unkeyed
    event after the keyed ones is a downgrade, even when the guards let it in."""
    def append_unkeyed(seq: int, prev: str) -> str:
        ev = AuditEvent(seq=seq, at=utcnow(), actor="setup", action="legacy.event",
                        subject_type="legacy", subject_id=str(seq), details={},
                        prev_hash=prev)
        ev.hash = sha256_link(prev, canonical_event(ev))
        with unit_of_work() as db:  # through the guards: one step from the head
            db.add(ev)
            db.flush()
            head = db.get(AuditHead, 1)
            head.seq, head.hash = ev.seq, ev.hash
        return ev.hash

    h = append_unkeyed(1, GENESIS)
    append_unkeyed(2, h)
    r = client.post("/v1/networks", json={"id": "cell-9", "name": "9", "kind": "wmps"})
    assert r.status_code == 201
    with unit_of_work() as db:
        res = verify_chain(db)
    assert res.valid and res.events == 3 and res.keyed_events == 1, res.problems
    append_unkeyed(4, _events()[-1].hash)
    _invalid(client, "event 4: unkeyed SHA-256 link after keyed events (the chain is keyed "
             "since event 3): a forgery")


def test_a_process_with_another_key_appends_nothing(client, history, monkeypatch):
    """A deployment that gave a process another key: it refuses to extend the chain (the
    request fails) instead of writing events nobody can verify."""
    monkeypatch.setenv("LVMCAL_AUDIT_KEY", "ab" * 32)
    r = client.post("/v1/networks", json={"id": "cell-2", "name": "2", "kind": "wmps"})
    assert r.status_code == 503 and r.json()["type"].endswith("/audit_key_unusable"), r.text
    assert "does not verify with this process's audit key" in r.json()["detail"]
    assert client.get("/v1/networks/cell-2").status_code == 404  # nothing stored
    with pytest.raises(AuditKeyError, match="does not verify with this process's audit key"), \
            unit_of_work() as db:
        lifecycle.approve(db, history["network"], 3, BOB, "approved")
    monkeypatch.delenv("LVMCAL_AUDIT_KEY")
    r = _verify(client)
    assert r["valid"] and r["events"] == 8


def test_the_key_file_is_created_once_with_mode_0600(env, monkeypatch):
    from service.audit.settings import key_file_path, require_key

    path = key_file_path()
    assert not path.exists() and load_key() is None  # verification never creates one
    key = require_key()
    assert path.stat().st_mode & 0o777 == 0o600 and require_key() == key
    monkeypatch.setenv("LVMCAL_AUDIT_KEY_FILE", str(path.with_name("other.key")))
    monkeypatch.setenv("LVMCAL_AUDIT_KEY_CREATE", "false")
    with pytest.raises(AuditKeyError, match="no audit key"):
        require_key()


def test_checkpoint_and_verify_commands(client, history, tmp_path, capsys):
    """``lvmcal audit-checkpoint --out`` and ``audit-verify --checkpoint`` (service.audit.cli,
    parsed as service.cli wires them)."""
    import argparse

    from service.audit.cli import (
        add_checkpoint_parser,
        add_verify_arguments,
        checkpoint_command,
        verify_command,
    )
    from tests.service.test_audit_chain import cli_json

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="cmd")
    add_checkpoint_parser(sub)
    verify = sub.add_parser("audit-verify")
    verify.add_argument("--versions", action="store_true")
    add_verify_arguments(verify)
    out = tmp_path / "anchor.json"
    assert checkpoint_command(parser.parse_args(["audit-checkpoint", "--out", str(out)])) == 0
    doc = cli_json(capsys)
    assert doc["seq"] == 8 and doc["key_id"] == load_key().key_id
    assert json.loads(out.read_text()) == doc
    args = parser.parse_args(["audit-verify", "--versions", "--checkpoint", str(out)])
    assert verify_command(args) == 0
    r = cli_json(capsys)
    assert r["valid"] and r["checkpoints"] == 2 and r["versions_checked"] == 3
    six = _events()[5]
    tamper(CHAIN, ["DELETE FROM audit_events WHERE seq > 6",
                   ("UPDATE audit_head SET seq = 6, hash = :h", {"h": six.hash})])
    assert verify_command(args) == 1
    assert any(f"checkpoint {out} (event 8" in p for p in cli_json(capsys)["problems"])


def test_roles_sql_owner_migrates_and_the_app_role_runs_the_service(env, monkeypatch):
    """deploy/postgres/roles.sql in a database of its own: the owner (not a superuser) runs
    the migrations and owns the tables, yet cannot skip the triggers; the application role
    runs the service and owns nothing."""
    import subprocess

    from sqlalchemy.engine import make_url

    from tests.conftest import PG_URL, ROOT, alembic_upgrade

    if not PG_URL:
        pytest.skip("PostgreSQL roles only")
    tag = uuid.uuid4().hex[:8]
    owner, app, db = f"lvmcal_owner_{tag}", f"lvmcal_app_{tag}", f"lvmcal_roles_{tag}"
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{db}"'))
    base = make_url(PG_URL).set(database=db)
    urls = {r: base.set(username=r).render_as_string(hide_password=False) for r in (owner, app)}
    try:
        subprocess.run(["psql", "-X", "-q", "-h", base.host or "127.0.0.1",
                        "-p", str(base.port or 5432), "-U", base.username or "postgres",
                        "-d", db, "-v", f"owner={owner}", "-v", f"app={app}",
                        "-f", str(ROOT / "deploy" / "postgres" / "roles.sql")],
                       check=True, capture_output=True, text=True)
        monkeypatch.setenv("LVMCAL_DB_APP_ROLE", app)
        alembic_upgrade(urls[owner])
        as_owner = create_engine(urls[owner])
        try:
            for sql, message in {"TRUNCATE audit_events": "TRUNCATE refused",
                                 f"UPDATE audit_head SET hash = '{'1' * 64}'": "one event",
                                 "SET session_replication_role = replica": "permission denied",
                                 }.items():
                with pytest.raises(Exception, match=message), as_owner.begin() as c:
                    c.execute(text(sql))
            with as_owner.connect() as c:
                assert set(c.execute(text("SELECT tableowner FROM pg_tables WHERE schemaname "
                                          "= 'public'")).scalars()) == {owner}
        finally:
            as_owner.dispose()
        monkeypatch.setenv("LVMCAL_DATABASE_URL", urls[app])
        get_settings.cache_clear()
        reset_engine()
        from tests.service.test_registry_support import make_network

        net = make_network("cell-r")
        add_version(net, calibration_from(NOMINAL_STATIONS, np.eye(9) * 1e-4))
        with unit_of_work() as s:
            lifecycle.approve(s, net, 1, BOB, "approved for production use")
        with unit_of_work() as s:
            assert verify_chain(s).valid
        for sql, message in {"DELETE FROM calibration_versions": "permission denied",
                             "ALTER TABLE audit_head DISABLE TRIGGER ALL": "must be owner"
                             }.items():
            with pytest.raises(Exception, match=message), unit_of_work() as s:
                s.execute(text(sql))
    finally:
        reset_engine()
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)'))
            for role in (app, owner):
                c.execute(text(f"DROP ROLE IF EXISTS {role}"))
        admin.dispose()
