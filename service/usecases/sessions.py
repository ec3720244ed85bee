"""Accepting an upload: store it verbatim with its SHA-256, create its job, audit both.

Everything happens in the caller's transaction, so a rejected upload leaves nothing behind.
Publishing the job to a queue happens only after the commit (see ``service.dispatch``).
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
from service.usecases.errors import NotFound, Unprocessable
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


def submit_session(db: Session, upload, raw: bytes, content_type: str, actor: str,
                   idempotency_key: str | None = None) -> tuple[MeasurementSession, Job, bool]:
    """Store ``raw`` (already validated as ``upload``) and queue its job.

    Returns (session, job, created); ``created`` is False when the same Idempotency-Key was
    seen before for this network with the same content (the original job is returned).
    """
    net = get_network(db, upload.network_id, field="network_id")
    if SESSION_KINDS[upload.kind] != net.kind:
        raise Unprocessable(f"a {upload.kind} session does not fit {net.kind} network "
                            f"{net.id!r}", field="kind", reason="wrong_network_kind")
    sha = hashlib.sha256(raw).hexdigest()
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
                 details={"kind": upload.kind, "bytes": len(raw), "job_id": job.id})
    return sess, job, True


def get_session_row(db: Session, session_id: str) -> MeasurementSession:
    sess = db.get(MeasurementSession, session_id)
    if sess is None:
        raise NotFound(f"session {session_id!r} not found")
    return sess
