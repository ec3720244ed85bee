"""Keyed hash chain over audit events.

Each event is linked to its predecessor::

    hash_k = HMAC-SHA256(chain_key, hash_{k-1} || canonical_json(event_k))    (keyed)
    hash_k = SHA-256(hash_{k-1} || canonical_json(event_k))                   (unkeyed)

with hash_0 = 64 zeros. ``chain_key`` is derived from the audit key, which lives outside the
database (:mod:`service.audit.settings`): whoever can write the database but does not hold
the key cannot produce a valid link, so editing a row and recomputing the later hashes is
detected. Events written before the chain was keyed (before migration 0008) keep their
SHA-256 links; every event since is keyed, and an unkeyed link after a keyed one is a
forgery (a downgrade). Which form an event has is told by which link its hash matches
(the derived key binds the MAC to this key; no column names it).

The head row (``audit_head``) is locked to append, so events are strictly sequential (seq
1, 2, 3 ...); the database lets the head move only one step forward onto the event just
stored (migration 0008). :func:`verify_chain` recomputes every link and checks the head,
the signed checkpoints kept outside the database (:mod:`service.audit.checkpoint`: a
truncation, a head rewound or a history rewritten since a checkpoint) and the records the
events are about (:mod:`service.audit.records`: a version, approval or job without its
events, or disagreeing with them).
"""

from __future__ import annotations

import hashlib
import hmac
import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit.settings import AuditKey, AuditKeyError, load_key, require_key
from service.db.jsonvalues import stored_form
from service.db.models import AuditEvent, AuditHead, utcnow

GENESIS = "0" * 64
MAX_PROBLEMS = 50


def _iso(t: datetime) -> str:
    if t.tzinfo is None:  # SQLite drops the zone; stored values are UTC
        t = t.replace(tzinfo=UTC)
    return t.astimezone(UTC).isoformat(timespec="microseconds")


def canonical_event(ev: AuditEvent) -> str:
    """The canonical JSON text of an event that its hash covers (every stored field)."""
    body: dict[str, Any] = {
        "seq": int(ev.seq),
        "at": _iso(ev.at),
        "actor": ev.actor,
        "action": ev.action,
        "subject_type": ev.subject_type,
        "subject_id": ev.subject_id,
        "network_id": ev.network_id,
        "before_sha256": ev.before_sha256,
        "after_sha256": ev.after_sha256,
        "details": ev.details or {},
    }
    if ev.site_id is not None:  # events without a network (migration 0006)
        body["site_id"] = ev.site_id
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def sha256_link(prev_hash: str, canonical: str) -> str:
    """The unkeyed link (events written before the chain was keyed)."""
    return hashlib.sha256((prev_hash + canonical).encode()).hexdigest()


def hmac_link(key: AuditKey, prev_hash: str, canonical: str) -> str:
    """The keyed link: HMAC-SHA256 with the chain key derived from the audit key."""
    return hmac.new(key.chain, (prev_hash + canonical).encode(), hashlib.sha256).hexdigest()


#: what an event's stored hash turned out to be (:func:`link_kind`)
KEYED, UNKEYED, MISMATCH, UNCHECKED = "keyed", "unkeyed", "mismatch", "unchecked"
_CONFIGURED: Any = object()  # "the configured key" (None means: verify without a key)


def link_kind(ev: AuditEvent, key: AuditKey | None = _CONFIGURED) -> str:
    """Whether ``ev.hash`` is its keyed link (``keyed``), its SHA-256 link (``unkeyed``),
    neither (``mismatch``: the event or its hash was changed) or, without a key, not its
    SHA-256 link (``unchecked``: keyed or changed, which only the key can tell).

    Re-hashes the event once (one :func:`canonical_event`)."""
    if key is _CONFIGURED:
        key = load_key()
    text = canonical_event(ev)
    if key is not None and hmac.compare_digest(hmac_link(key, ev.prev_hash, text), ev.hash):
        return KEYED
    if hmac.compare_digest(sha256_link(ev.prev_hash, text), ev.hash):
        return UNKEYED
    return MISMATCH if key is not None else UNCHECKED


def event_problem(ev: AuditEvent, key: AuditKey | None = _CONFIGURED) -> str | None:
    """The problem with one event's own hash (None: it is its keyed or unkeyed link)."""
    kind = link_kind(ev, key)
    if kind == MISMATCH:
        return f"event {ev.seq}: content does not match its hash"
    if kind == UNCHECKED:
        return (f"event {ev.seq}: not a SHA-256 link; its MAC cannot be checked without the "
                "audit key")
    return None


def _check_head_event(db: Session, head: AuditHead, key: AuditKey) -> None:
    """Refuse to extend a chain whose last event this key did not write: a process with
    another key than the chain's (a deployment that gave its API and workers different
    keys) would make every later event unverifiable."""
    if head.seq == 0:
        return
    last = db.get(AuditEvent, head.seq)
    if last is None:
        raise AuditKeyError(f"the audit chain head names event {head.seq}, which does not "
                            "exist; nothing is appended (run lvmcal audit-verify)")
    if link_kind(last, key) not in (KEYED, UNKEYED):
        raise AuditKeyError(
            f"the audit chain's last event ({head.seq}) does not verify with this process's "
            f"audit key (key id {key.key_id}, from {key.source}): every process writing "
            "audit events needs the same key (LVMCAL_AUDIT_KEY / LVMCAL_AUDIT_KEY_FILE), or "
            "the event was altered; nothing is appended (run lvmcal audit-verify)")


def append_event(
    db: Session,
    *,
    actor: str,
    action: str,
    subject_type: str,
    subject_id: str,
    network_id: str | None = None,
    before_sha256: str | None = None,
    after_sha256: str | None = None,
    details: dict[str, Any] | None = None,
    site_id: str | None = None,
) -> AuditEvent:
    """Append one keyed event in the caller's transaction (it commits with the change it
    records). The event is stored before the head moves onto it: the database lets the
    head move only onto an existing event that links to the old head (migration 0008)."""
    key = require_key()
    head = db.execute(select(AuditHead).where(AuditHead.id == 1).with_for_update()).scalar_one()
    _check_head_event(db, head, key)
    ev = AuditEvent(
        seq=head.seq + 1,
        at=utcnow(),
        actor=actor,
        action=action,
        subject_type=subject_type,
        subject_id=subject_id,
        network_id=network_id,
        before_sha256=before_sha256,
        after_sha256=after_sha256,
        details=stored_form(details or {}),  # as every backend gives it back (no -0.0)
        prev_hash=head.hash,
        site_id=site_id,
    )
    ev.hash = hmac_link(key, head.hash, canonical_event(ev))
    db.add(ev)
    db.flush()
    head.seq = ev.seq
    head.hash = ev.hash
    db.flush()
    from service.webhooks.events import on_audit_event

    on_audit_event(db, ev)  # webhook deliveries commit with the event (service.webhooks)
    return ev


@dataclass(frozen=True)
class ChainVerification:
    valid: bool
    events: int
    head_hash: str
    problems: list[str]
    #: events with a keyed link (the rest before them are the unkeyed, pre-0008 ones)
    keyed_events: int = 0
    #: the id of the key the MACs were checked with; None: verified without the key
    key_id: str | None = None
    #: signed checkpoints compared with the chain (:mod:`service.audit.checkpoint`)
    checkpoints: int = 0
    #: records cross-checked against their events (:func:`service.audit.records.verify_records`)
    records: dict[str, int] = field(default_factory=dict)


class _Scan:
    """Walks the chain in seq order, one event at a time."""

    def __init__(self, key: AuditKey | None, wanted: set[int]):
        self.key, self.wanted = key, wanted
        self.problems: list[str] = []
        self.prev, self.expected, self.count, self.last = GENESIS, 1, 0, 0
        self.keyed, self.first_keyed, self.unchecked = 0, None, []
        self.hashes: dict[int, str] = {}  # seq -> stored hash, for the checkpoints' seqs

    def event(self, ev: AuditEvent) -> None:
        seq = int(ev.seq)
        if seq != self.expected:
            self.problems.append(f"events {self.expected}..{seq - 1} are missing")
        if ev.prev_hash != self.prev:
            self.problems.append(f"event {seq}: link to the previous event is broken")
        kind = link_kind(ev, self.key)
        if kind == MISMATCH:
            self.problems.append(f"event {seq}: content does not match its hash")
        elif kind == UNKEYED and (self.first_keyed is not None or self.unchecked):
            since = self.first_keyed or self.unchecked[0]
            self.problems.append(f"event {seq}: unkeyed SHA-256 link after keyed events (the "
                                 f"chain is keyed since event {since}): a forgery")
        elif kind == KEYED:
            self.keyed += 1
            self.first_keyed = self.first_keyed or seq
        elif kind == UNCHECKED:
            self.unchecked.append(seq)
        if seq in self.wanted:
            self.hashes[seq] = ev.hash
        self.prev, self.expected, self.last = ev.hash, seq + 1, seq
        self.count += 1


@contextmanager
def snapshot(db: Session) -> Iterator[Session]:
    """A session that reads one consistent state of the database, so that events appended
    while a verification runs do not look like a broken head or a record without its events.

    PostgreSQL: a read-only REPEATABLE READ transaction on a connection of its own (it sees
    what was committed when it started). SQLite: ``db`` itself -- its transaction began with
    ``BEGIN IMMEDIATE``, so no other writer commits while it reads (and a second connection
    would wait for that lock)."""
    bind = db.get_bind()
    if bind.dialect.name != "postgresql":
        yield db
        return
    engine = getattr(bind, "engine", bind)
    with engine.connect().execution_options(isolation_level="REPEATABLE READ") as conn:
        conn.exec_driver_sql("SET TRANSACTION READ ONLY")
        with Session(bind=conn) as snap:
            yield snap
        conn.rollback()


def verify_chain(db: Session, *, batch: int = 5000, key: AuditKey | None = _CONFIGURED,
                 checkpoints: list | None = None, records: bool = True) -> ChainVerification:
    """Recompute every link and check the head, the checkpoints and the records, in one
    consistent snapshot of the committed database (:func:`snapshot`).

    ``key``: default the configured audit key (never created here); ``None`` verifies
    without it -- keyed events then cannot be checked, and the result is not valid.
    ``checkpoints``: :class:`service.audit.checkpoint.Checkpoint` objects to check besides
    those in the checkpoint directory. ``records``: cross-check networks, sessions, jobs,
    calibration versions, approvals and activations against their events
    (:func:`service.audit.records.verify_records`).
    """
    from service.audit.checkpoint import compare_checkpoints, stored_checkpoints

    if key is _CONFIGURED:
        key = load_key()
    cps = [*stored_checkpoints(), *(checkpoints or [])]
    with snapshot(db) as snap:
        scan, head = _scan(snap, key, {c.seq for c in cps}, batch)
        checked, record_problems = ({}, [])
        if records:
            from service.audit.records import verify_records

            checked, record_problems = verify_records(snap, batch=batch)
    problems = scan.problems
    if scan.unchecked:
        problems.append(f"{len(scan.unchecked)} keyed events (from event {scan.unchecked[0]}) "
                        "cannot be checked without the audit key: set LVMCAL_AUDIT_KEY or "
                        "LVMCAL_AUDIT_KEY_FILE to verify their MACs")
    if head[0] != scan.last or head[1] != scan.prev:
        problems.append(
            f"chain head says event {head[0]} ({head[1][:12]}...), log ends at {scan.last}"
        )
    problems += compare_checkpoints(cps, scan.hashes, head[0], key)
    problems += record_problems
    return ChainVerification(not problems, scan.count, scan.prev, problems[:MAX_PROBLEMS],
                             keyed_events=scan.keyed, key_id=key.key_id if key else None,
                             checkpoints=len(cps), records=checked)


def _scan(db: Session, key: AuditKey | None, wanted: set[int], batch: int
          ) -> tuple[_Scan, tuple[int, str]]:
    """Every event in seq order, then the head row (seq, hash)."""
    scan = _Scan(key, wanted)
    held = {id(o) for o in db.identity_map.values()}  # the caller's own objects stay
    while True:
        rows = db.execute(
            select(AuditEvent).where(AuditEvent.seq > scan.last).order_by(AuditEvent.seq)
            .limit(batch)
        ).scalars().all()
        if not rows:
            break
        for ev in rows:
            scan.event(ev)
            if id(ev) not in held:
                db.expunge(ev)
    head = db.execute(select(AuditHead.seq, AuditHead.hash).where(AuditHead.id == 1)).one()
    return scan, (int(head[0]), head[1])
