"""The audit log: list events (cursor pagination) and verify the hash chain."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query
from sqlalchemy.orm import Session

from schemas.versions import AuditEventList, AuditEventOut, AuditVerification
from service.api.deps import db_session
from service.audit import verify_chain
from service.registry.events import event_dict, list_events
from service.registry.versions import verify_all_versions
from service.security import Actor, requires
from service.usecases.pagination import Cursor, decode_cursor, encode_cursor

router = APIRouter(prefix="/audit", tags=["audit"])


@router.get("/events", response_model=AuditEventList,
            summary="The site's audit events in chain order (filters: network, subject, "
                    "action, actor)")
def get_events(network_id: str | None = Query(None, max_length=64),
               subject_id: str | None = Query(None, max_length=64),
               action: str | None = Query(None, max_length=64),
               actor_name: str | None = Query(None, alias="actor", max_length=200),
               limit: int = Query(100, ge=1, le=1000), cursor: Cursor = None,
               db: Session = Depends(db_session),
               actor: Actor = Depends(requires("audit"))) -> AuditEventList:
    rows = list_events(db, site=actor.site, network_id=network_id, subject_id=subject_id,
                       action=action, actor=actor_name, after=decode_cursor(cursor, int),
                       limit=limit)
    return AuditEventList(items=[AuditEventOut(**event_dict(e)) for e in rows],
                          next_cursor=encode_cursor(rows[-1].seq) if len(rows) == limit
                          else None)


@router.get("/verify", response_model=AuditVerification,
            summary="Recompute every link of the hash chain; report tampering")
def verify(versions: bool = Query(False, description="Also re-hash every calibration "
                                  "version's stored content and covariance."),
           db: Session = Depends(db_session),
           actor: Actor = Depends(requires("audit"))) -> AuditVerification:
    """The chain is one for the whole service (every site's events are links of it), so
    this verifies all of it; it reveals the total count and head hash, nothing else."""
    res = verify_chain(db)
    problems = list(res.problems)
    checked = None
    if versions:
        checked, version_problems = verify_all_versions(db)
        problems += version_problems
    return AuditVerification(valid=not problems, events=res.events, head_hash=res.head_hash,
                             problems=problems, versions_checked=checked)
