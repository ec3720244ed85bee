"""Signed checkpoints of the audit chain head, kept outside the database.

A checkpoint says "the chain had event ``seq`` with hash ``hash`` at time ``at``", signed
with the checkpoint key derived from the audit key (HMAC-SHA256; ``key_id`` names the key)::

    {"type": "lvmcal.audit-checkpoint", "version": 1, "seq": 208, "hash": "9f0c...",
     "at": "2026-12-15T10:00:00.123456+00:00", "key_id": "3b1f...", "alg": "HMAC-SHA256",
     "signature": "5d2e..."}

Every checkpoint taken is also written to the checkpoint directory
(``LVMCAL_AUDIT_CHECKPOINT_DIR``, default ``<data_dir>/audit-checkpoints``) as
``checkpoint-<seq>.json``; QA reports print the one taken when they are built, and
``lvmcal audit-checkpoint`` writes one where it is told. :func:`service.audit.verify_chain`
reads every checkpoint in that directory (and any it is given) and checks that event
``seq`` is still in the chain with that hash. The chain's hashes are cumulative, so this
finds, since the checkpoint: a truncation or a head rewound (the event is gone), and any
rewrite of an event up to ``seq`` with the later hashes recomputed (its hash differs) --
even by someone who can change the database and holds the key, as long as they cannot
change the checkpoints already taken. Copy them somewhere the database owner cannot write
(another host, WORM storage, the printed reports).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit.settings import AuditKey, checkpoint_dir, load_key
from service.db.models import AuditHead, utcnow

log = logging.getLogger(__name__)

TYPE, VERSION, ALG = "lvmcal.audit-checkpoint", 1, "HMAC-SHA256"


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint read back (from a file or a document); ``error`` if it is unreadable."""

    source: str
    seq: int = 0
    hash: str = ""
    doc: dict | None = None
    error: str | None = None

    @classmethod
    def from_doc(cls, doc: Any, source: str) -> Checkpoint:
        try:
            if doc.get("type") != TYPE:
                raise ValueError(f"not a {TYPE}")
            return cls(source, int(doc["seq"]), str(doc["hash"]), dict(doc))
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            return cls(source, error=f"{type(exc).__name__}: {exc}")

    @classmethod
    def read(cls, path: Path) -> Checkpoint:
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            return cls(str(path), error=f"{type(exc).__name__}: {exc}")
        return cls.from_doc(doc, str(path))


def _signed_text(doc: dict) -> bytes:
    body = {k: v for k, v in doc.items() if k != "signature"}
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def sign(doc: dict, key: AuditKey) -> str:
    return hmac.new(key.checkpoint, _signed_text(doc), hashlib.sha256).hexdigest()


def checkpoint_doc(seq: int, hash_: str, key: AuditKey | None) -> dict[str, Any]:
    """The checkpoint of head (``seq``, ``hash_``) now, signed if there is a key."""
    doc: dict[str, Any] = {"type": TYPE, "version": VERSION, "seq": int(seq), "hash": hash_,
                           "at": utcnow().isoformat(timespec="microseconds"),
                           "key_id": key.key_id if key else None, "alg": ALG if key else None}
    doc["signature"] = sign(doc, key) if key else None
    return doc


def store(doc: dict, directory: Path | None = None) -> Path | None:
    """Write ``doc`` as ``checkpoint-<seq>.json`` in the checkpoint directory (kept if a
    checkpoint of that seq is there already: it anchors the same event). None for the
    empty chain or an unsigned checkpoint (nothing to anchor)."""
    if not doc.get("seq") or not doc.get("signature"):
        return None
    directory = Path(directory or checkpoint_dir())
    path = directory / f"checkpoint-{int(doc['seq']):012d}.json"
    if path.exists():
        return path
    directory.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return path


def take(db: Session, *, out: Path | None = None, keep: bool = True) -> dict[str, Any]:
    """A signed checkpoint of the chain head as ``db`` sees it; written to the checkpoint
    directory (``keep``) and to ``out`` if given. The key is created on first use like for
    appending (embedded mode)."""
    head = db.execute(select(AuditHead.seq, AuditHead.hash).where(AuditHead.id == 1)).one()
    doc = checkpoint_doc(int(head[0]), head[1], load_key(create=True))
    if keep:
        store(doc)
    if out is not None:
        Path(out).write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return doc


def report_head(db: Session) -> dict[str, Any]:
    """The audit head as QA reports print it: seq and hash read now, and the signed
    checkpoint of it (also kept in the checkpoint directory). Never raises: a report says
    why the head is unavailable instead."""
    try:
        doc = take(db)
    except Exception as exc:  # reports must not fail on a DB or disk hiccup; they say so
        log.warning("audit checkpoint for a report failed: %s", exc)
        return {"available": False, "reason": f"{exc.__class__.__name__}: {exc}"[:300]}
    return {"available": True, "seq": doc["seq"], "hash": doc["hash"], "read_at": doc["at"],
            "verified": False, "checkpoint": {k: doc[k] for k in
                                              ("at", "key_id", "alg", "signature")}}


def stored_checkpoints(directory: Path | None = None) -> list[Checkpoint]:
    """Every checkpoint in the checkpoint directory, by file name (= by seq)."""
    directory = Path(directory or checkpoint_dir())
    if not directory.is_dir():
        return []
    return [Checkpoint.read(p) for p in sorted(directory.glob("checkpoint-*.json"))]


def signature_problem(cp: Checkpoint, key: AuditKey | None) -> str | None:
    """Why ``cp``'s signature cannot be trusted (None: it is this key's valid signature)."""
    doc = cp.doc or {}
    if not doc.get("signature"):
        return f"checkpoint {cp.source}: not signed"
    if key is None:
        return f"checkpoint {cp.source}: its signature cannot be checked without the audit key"
    if doc.get("key_id") != key.key_id:
        return (f"checkpoint {cp.source}: signed with key {doc.get('key_id')}, not the "
                f"configured key {key.key_id}")
    if doc.get("alg") != ALG or not hmac.compare_digest(sign(doc, key), str(doc["signature"])):
        return f"checkpoint {cp.source}: signature does not match (the checkpoint was altered)"
    return None


def compare_checkpoints(cps: list[Checkpoint], hashes: dict[int, str], head_seq: int,
                        key: AuditKey | None) -> list[str]:
    """Problems of the chain against ``cps``: ``hashes`` maps the checkpoints' seqs to the
    stored hashes of those events (absent: no such event), ``head_seq`` is the head row's."""
    problems = []
    for cp in cps:
        if cp.error:
            problems.append(f"checkpoint {cp.source}: unreadable ({cp.error})")
            continue
        why = signature_problem(cp, key)
        if why:
            problems.append(why)
            if key is not None:
                continue  # a forged checkpoint says nothing about the chain
        if cp.seq <= 0:
            continue
        at = f"checkpoint {cp.source} (event {cp.seq}, {cp.hash[:12]}...)"
        if cp.seq not in hashes:
            gone = ("the chain was truncated or its head rewound" if cp.seq > head_seq
                    else "it was deleted")
            problems.append(f"{at}: event {cp.seq} is no longer in the chain (the head is at "
                            f"event {head_seq}): {gone}")
        elif hashes[cp.seq] != cp.hash:
            problems.append(f"{at}: event {cp.seq} now has hash {hashes[cp.seq][:12]}...: the "
                            "history up to it was rewritten")
    return problems
