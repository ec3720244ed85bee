"""Hash chain over audit events.

hash_k = SHA-256(hash_{k-1} || canonical_json(event_k)), hash_0 = 64 zeros. The head row
(``audit_head``) is locked to append, so events are strictly sequential (seq 1, 2, 3 ...).
Changing any stored field changes that event's hash; deleting a row breaks the sequence
or the link to the next event; truncating the tail disagrees with the head row.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.db.models import AuditEvent, AuditHead, utcnow

GENESIS = "0" * 64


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


def _link(prev_hash: str, ev: AuditEvent) -> str:
    return hashlib.sha256((prev_hash + canonical_event(ev)).encode()).hexdigest()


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
    """Append one event in the caller's transaction (it commits with the change it records)."""
    head = db.execute(select(AuditHead).where(AuditHead.id == 1).with_for_update()).scalar_one()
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
        details=details or {},
        prev_hash=head.hash,
        site_id=site_id,
    )
    ev.hash = _link(head.hash, ev)
    db.add(ev)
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


def verify_chain(db: Session, *, batch: int = 5000) -> ChainVerification:
    """Recompute every link; report the first problems found (tampered, missing, reordered)."""
    problems: list[str] = []
    prev, expected_seq, count = GENESIS, 1, 0
    last_seq = 0
    while True:
        rows = db.execute(
            select(AuditEvent).where(AuditEvent.seq > last_seq).order_by(AuditEvent.seq)
            .limit(batch)
        ).scalars().all()
        if not rows:
            break
        for ev in rows:
            if ev.seq != expected_seq:
                problems.append(f"events {expected_seq}..{ev.seq - 1} are missing")
            if ev.prev_hash != prev:
                problems.append(f"event {ev.seq}: link to the previous event is broken")
            if _link(ev.prev_hash, ev) != ev.hash:
                problems.append(f"event {ev.seq}: content does not match its hash")
            prev, expected_seq, last_seq = ev.hash, ev.seq + 1, ev.seq
            count += 1
        db.expunge_all()
    head = db.execute(select(AuditHead).where(AuditHead.id == 1)).scalar_one()
    if head.seq != last_seq or head.hash != prev:
        problems.append(
            f"chain head says event {head.seq} ({head.hash[:12]}...), log ends at {last_seq}"
        )
    return ChainVerification(not problems, count, prev, problems[:50])
