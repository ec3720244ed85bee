"""Reading the audit log (appending lives in :mod:`service.audit.chain`)."""

from __future__ import annotations

from collections.abc import Iterable

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from service.db.models import AuditEvent, AuditHead
from service.security import normalise_actor
from service.usecases.scope import site_network_ids


def list_events(db: Session, *, site: str | None = None, network_id: str | None = None,
                subject_id: str | None = None, action: str | None = None,
                actor: str | None = None, after: int | None = None,
                limit: int = 100) -> list[AuditEvent]:
    """Events in chain order (ascending seq) after cursor ``after`` (a seq); with ``site``
    only that site's: of its networks, or without a network but of the site (keys)."""
    stmt = select(AuditEvent).order_by(AuditEvent.seq).limit(limit)
    if site is not None:
        stmt = stmt.where(or_(AuditEvent.network_id.in_(site_network_ids(site)),
                              AuditEvent.site_id == site))
    if actor:
        stmt = stmt.where(AuditEvent.actor == normalise_actor(actor))
    if network_id:
        stmt = stmt.where(AuditEvent.network_id == network_id)
    if subject_id:
        stmt = stmt.where(AuditEvent.subject_id == subject_id)
    if action:
        stmt = stmt.where(AuditEvent.action == action)
    if after is not None:
        stmt = stmt.where(AuditEvent.seq > after)
    return list(db.execute(stmt).scalars())


def events_about(db: Session, subject_ids: Iterable[str]) -> list[AuditEvent]:
    """Every event whose subject is one of ``subject_ids``, in chain order."""
    ids = [s for s in subject_ids if s]
    if not ids:
        return []
    stmt = (select(AuditEvent).where(or_(*(AuditEvent.subject_id == s for s in ids)))
            .order_by(AuditEvent.seq))
    return list(db.execute(stmt).scalars())


def chain_head(db: Session) -> AuditHead:
    """The chain head row (last seq and hash)."""
    return db.execute(select(AuditHead).where(AuditHead.id == 1)).scalar_one()


def event_dict(ev: AuditEvent) -> dict:
    """An event with every stored field (what its hash covers, plus the links)."""
    return {"seq": ev.seq, "at": ev.at, "actor": ev.actor, "action": ev.action,
            "subject_type": ev.subject_type, "subject_id": ev.subject_id,
            "network_id": ev.network_id, "before_sha256": ev.before_sha256,
            "after_sha256": ev.after_sha256, "details": ev.details or {},
            "prev_hash": ev.prev_hash, "hash": ev.hash}
