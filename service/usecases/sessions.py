"""Accepting an upload: store it verbatim with its SHA-256, create its job, audit both.

Everything happens in the caller's transaction, so a rejected upload leaves nothing behind.
Publishing the job to a queue happens only after the commit (see ``service.dispatch``).

**The same bytes twice.** An upload without an Idempotency-Key whose bytes (SHA-256) were
uploaded before for the same network is refused with 409 ``duplicate_session`` naming the
earlier session and its job (the newest, if there are several), unless the caller asks for
a re-run (``rerun=True``): then a new session and job are stored and the upload's audit
event names the session it re-runs (``details.rerun_of``). With an Idempotency-Key the key
decides (the same key and bytes answer the original job; a new key is a new session).

What the database guarantees: re-runs are allowed, so there is no unique index on
(network_id, sha256); the lookup uses the index on ``sessions.sha256``. Two identical
uploads at once are serialised by a row lock on the network (``SELECT ... FOR UPDATE``,
taken before the lookup and held until the upload's transaction ends; the same lock the
version numbering takes, always before the audit head, so the lock order is the same
everywhere): the second one looks up after the first has committed (PostgreSQL, READ
COMMITTED: each statement sees what was committed before it) and is refused. SQLite takes
its write lock at ``BEGIN IMMEDIATE`` (``service.db.engine``), which serialises the two
transactions as a whole. Bytes are compared, not meaning: the same table sent as a
multipart body with another boundary, or JSON with other spacing, is another upload.
"""

from __future__ import annotations

import hashlib
from typing import Any

from pydantic import TypeAdapter
from sqlalchemy import select
from sqlalchemy.orm import Session

from schemas import csv_tables
from schemas.sessions import SESSION_KINDS, SessionUpload
from service.audit import append_event
from service.db.models import CalibrationVersion, Job, MeasurementSession
from service.settings import get_settings
from service.usecases.errors import Conflict, NotFound, Unprocessable
from service.usecases.networks import get_network

_UPLOAD: TypeAdapter[Any] = TypeAdapter(SessionUpload)


def parse_upload(raw: bytes, content_type: str) -> Any:
    """Validate an upload as received (or as stored): the one parser of API and worker.

    ``application/json`` is validated directly; ``multipart/form-data`` (JSON envelope plus
    CSV tables, see ``schemas.csv_tables``) is first composed into the equivalent dict, so
    both go through the same models. Raises ``pydantic.ValidationError`` or
    ``csv_tables.TableError``.
    """
    if csv_tables.is_multipart(content_type):
        return _UPLOAD.validate_python(csv_tables.compose_session(raw, content_type))
    return _UPLOAD.validate_json(raw)


def resolve_calibration_version(db: Session, network_id: str, wanted: str | int,
                                field: str) -> CalibrationVersion:
    """The version a measurement uses: the active one at submission, or a pinned number."""
    stmt = select(CalibrationVersion).where(CalibrationVersion.network_id == network_id)
    if wanted == "active":
        stmt = stmt.where(CalibrationVersion.status == "active")
    else:
        stmt = stmt.where(CalibrationVersion.number == int(wanted))
    version = db.execute(stmt).scalar_one_or_none()
    if version is None:
        what = "no active calibration version" if wanted == "active" else f"no version {wanted}"
        raise Unprocessable(f"network {network_id!r} has {what}", field=field,
                            reason="unknown_calibration_version")
    if version.status in ("rejected", "retired"):
        raise Unprocessable(f"calibration version {version.number} is {version.status}",
                            field=field, reason="unusable_calibration_version")
    return version


class DuplicateSession(Conflict):
    """409: these bytes were uploaded before for this network (see the module docstring).

    ``session_id`` / ``job_id`` name the earlier upload; the problem's ``Location`` header
    points at its job, as the 202 of the first upload did."""

    title, reason = "Session already uploaded", "duplicate_session"

    def __init__(self, network_id: str, session: MeasurementSession, job: Job | None):
        self.session_id, self.job_id = session.id, job.id if job else None
        what = f"session {session.id}" + (f" (job {job.id}, {job.status})" if job else "")
        super().__init__(f"these bytes were already uploaded for network {network_id!r} as "
                         f"{what}; send them again with ?rerun=true to compute them again",
                         field="body")
        self.headers = {"Location": f"/v1/jobs/{job.id}"} if job else {}


def find_duplicate(db: Session, network_id: str, sha256: str
                   ) -> tuple[MeasurementSession, Job | None] | None:
    """The newest session of ``network_id`` with these bytes, and its job (or None)."""
    old = db.execute(select(MeasurementSession).where(
        MeasurementSession.sha256 == sha256, MeasurementSession.network_id == network_id)
        .order_by(MeasurementSession.uploaded_at.desc(), MeasurementSession.id.desc())
        .limit(1)).scalar_one_or_none()
    if old is None:
        return None
    return old, db.execute(select(Job).where(Job.session_id == old.id)).scalar_one_or_none()


def submit_session(db: Session, upload, raw: bytes, content_type: str, actor: str,
                   idempotency_key: str | None = None, *,
                   rerun: bool = False) -> tuple[MeasurementSession, Job, bool]:
    """Store ``raw`` (already validated as ``upload``) and queue its job.

    Returns (session, job, created); ``created`` is False when the same Idempotency-Key was
    seen before for this network with the same content (the original job is returned).
    Without a key, bytes already uploaded for the network raise :class:`DuplicateSession`
    (409) unless ``rerun``: then they are stored again and the audit event names the
    session re-run (``rerun_of``).
    """
    sha = hashlib.sha256(raw).hexdigest()
    # without a key, lock the network first: concurrent identical uploads look up in turn
    net = get_network(db, upload.network_id, field="network_id",
                      for_update=not idempotency_key)
    if SESSION_KINDS[upload.kind] != net.kind:
        raise Unprocessable(f"a {upload.kind} session does not fit {net.kind} network "
                            f"{net.id!r}", field="kind", reason="wrong_network_kind")
    rerun_of = None
    if idempotency_key:
        old = db.execute(select(MeasurementSession).where(
            MeasurementSession.network_id == net.id,
            MeasurementSession.idempotency_key == idempotency_key)).scalar_one_or_none()
        if old is not None:
            if old.sha256 != sha:
                raise Unprocessable("Idempotency-Key reused with a different body",
                                    field="Idempotency-Key", reason="idempotency_mismatch")
            job = db.execute(select(Job).where(Job.session_id == old.id)).scalar_one()
            return old, job, False
    else:
        dup = find_duplicate(db, net.id, sha)
        if dup is not None and not rerun:
            raise DuplicateSession(net.id, *dup)
        rerun_of = dup[0].id if dup is not None else None

    version_id = None
    wanted = getattr(upload.data, "calibration_version", None)
    if wanted is not None:
        version_id = resolve_calibration_version(
            db, net.id, wanted, "data.calibration_version").id

    sess = MeasurementSession(
        network_id=net.id, kind=upload.kind, raw=raw, content_type=content_type, sha256=sha,
        size_bytes=len(raw), idempotency_key=idempotency_key, measured_at=upload.measured_at,
        operator=upload.operator, uploaded_by=actor,
    )
    db.add(sess)
    db.flush()
    job = Job(network_id=net.id, session_id=sess.id, kind=upload.kind, status="queued",
              attempts=0, max_attempts=get_settings().job_max_attempts, created_by=actor,
              calibration_version_id=version_id)
    db.add(job)
    db.flush()
    append_event(db, actor=actor, action="session.uploaded", subject_type="session",
                 subject_id=sess.id, network_id=net.id, after_sha256=sha,
                 details={"kind": upload.kind, "bytes": len(raw), "job_id": job.id,
                          **({"rerun_of": rerun_of} if rerun_of else {})})
    return sess, job, True


def get_session_row(db: Session, session_id: str) -> MeasurementSession:
    sess = db.get(MeasurementSession, session_id)
    if sess is None:
        raise NotFound(f"session {session_id!r} not found")
    return sess
