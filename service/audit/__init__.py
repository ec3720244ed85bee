"""Tamper-evident audit log: an append-only, keyed hash chain of events, its guards in the
database (migrations 0001, 0008), signed checkpoints of its head kept outside the database,
and cross-checks of the records against their events (docs/audit.md)."""

from service.audit.chain import (
    ChainVerification,
    append_event,
    canonical_event,
    event_problem,
    link_kind,
    verify_chain,
)
from service.audit.checkpoint import report_head
from service.audit.records import verify_records
from service.audit.settings import AuditKeyError, load_key

__all__ = ["AuditKeyError", "ChainVerification", "append_event", "canonical_event",
           "event_problem", "link_kind", "load_key", "report_head", "verify_chain",
           "verify_records"]
