"""Tamper-evident audit log: an append-only hash chain of events."""

from service.audit.chain import ChainVerification, append_event, canonical_event, verify_chain

__all__ = ["ChainVerification", "append_event", "canonical_event", "verify_chain"]
