"""Tables. The schema is built only by Alembic (``migrations/``); a test checks they agree.

Relationships are ``lazy="raise"``: every query is explicit, in a repository or use case.
Times are timezone-aware UTC.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    text,
)
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.orm import Mapped, deferred, mapped_column

from service.db.base import Base

JSONType = JSON().with_variant(JSONB(), "postgresql")


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC datetimes on every backend (SQLite drops the zone: put it back)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        return value

    def process_result_value(self, value, dialect):
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        return value
# SQLite only auto-increments INTEGER PRIMARY KEY; PostgreSQL gets a BIGINT identity.
BigIntPK = BigInteger().with_variant(Integer(), "sqlite")

JOB_STATUSES = ("queued", "running", "succeeded", "failed")
VERSION_STATUSES = ("candidate", "approved", "active", "superseded", "rejected", "retired")


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_id() -> str:
    return uuid.uuid4().hex


class Network(Base):
    """A physical installation: a cell's laser-tracker stations or wMPS transmitters."""

    __tablename__ = "networks"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    kind: Mapped[str] = mapped_column(String(32))  # multilateration | wmps
    description: Mapped[str | None] = mapped_column(Text)
    instruments: Mapped[list] = mapped_column(JSONType, default=list)  # ids + serials
    tolerances: Mapped[dict] = mapped_column(JSONType, default=dict)
    created_by: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # Highest calibration version number issued; bumped under a row lock.
    last_version: Mapped[int] = mapped_column(Integer, default=0)
    # The plant / tenant the network belongs to: only keys of this site see it and what
    # hangs off it (sessions, jobs, versions, reports, audit events; migration 0006).
    site_id: Mapped[str] = mapped_column(String(64), index=True, default="default",
                                         server_default="default")

    __table_args__ = (CheckConstraint("kind IN ('multilateration', 'wmps')", name="kind"),)


class MeasurementSession(Base):
    """One upload, kept verbatim with its SHA-256 so any result can be recomputed."""

    __tablename__ = "sessions"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    network_id: Mapped[str] = mapped_column(ForeignKey("networks.id"), index=True)
    kind: Mapped[str] = mapped_column(String(64))
    raw: Mapped[bytes] = deferred(mapped_column(LargeBinary))
    content_type: Mapped[str] = mapped_column(String(255))
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    size_bytes: Mapped[int] = mapped_column(Integer)
    idempotency_key: Mapped[str | None] = mapped_column(String(200))
    measured_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    operator: Mapped[str | None] = mapped_column(String(200))
    uploaded_by: Mapped[str] = mapped_column(String(200))
    uploaded_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    __table_args__ = (UniqueConstraint("network_id", "idempotency_key", name="idempotency"),)


class Job(Base):
    """A computation. Its state lives here: queued -> running -> succeeded | failed."""

    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    network_id: Mapped[str] = mapped_column(ForeignKey("networks.id"), index=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"), unique=True)
    kind: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16), default="queued")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    worker: Mapped[str | None] = mapped_column(String(200))
    calibration_version_id: Mapped[str | None] = mapped_column(
        ForeignKey("calibration_versions.id")
    )  # the version a measurement job uses (resolved at submission)
    created_by: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    queued_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    published_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    duration_s: Mapped[float | None] = mapped_column(Float)
    error: Mapped[dict | None] = mapped_column(JSONType)
    # the job's HTML / PDF documents (and its version's): rendered after it succeeded, as a
    # work item of their own (migration 0005): pending -> rendering -> ready | failed
    report_status: Mapped[str | None] = mapped_column(String(16), index=True)
    report_attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    report_claimed_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    report_error: Mapped[dict | None] = mapped_column(JSONType)

    __table_args__ = (
        CheckConstraint(
            "status IN ('queued', 'running', 'succeeded', 'failed')", name="status"
        ),
        Index("ix_jobs_status_queued_at", "status", "queued_at"),
    )


class JobResult(Base):
    """The outcome of a succeeded job: the engine's result and the QA report (JSON)."""

    __tablename__ = "results"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), unique=True)
    summary: Mapped[dict] = mapped_column(JSONType)
    payload: Mapped[dict] = deferred(mapped_column(JSONType))
    report: Mapped[dict | None] = deferred(mapped_column(JSONType))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Artifact(Base):
    """A rendered document (HTML / PDF report) belonging to a job or a calibration version."""

    __tablename__ = "artifacts"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    job_id: Mapped[str | None] = mapped_column(ForeignKey("jobs.id"), index=True)
    calibration_version_id: Mapped[str | None] = mapped_column(
        ForeignKey("calibration_versions.id"), index=True
    )
    name: Mapped[str] = mapped_column(String(100))  # report.html, report.pdf
    media_type: Mapped[str] = mapped_column(String(100))
    content: Mapped[bytes] = deferred(mapped_column(LargeBinary))
    sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # Version documents: the version's ``status_changed_at`` they were rendered for (null =
    # a candidate never moved). A document whose value differs from the version's is stale
    # and is re-rendered (migration 0004; :mod:`service.registry.export`).
    version_state_at: Mapped[datetime | None] = mapped_column(UTCDateTime())

    __table_args__ = (
        UniqueConstraint("job_id", "name", name="job_name"),
        UniqueConstraint("calibration_version_id", "name", name="version_name"),
    )


class CalibrationVersion(Base):
    """An immutable calibration record, numbered 1, 2, 3 ... per network.

    Migration 0002 adds a guard trigger: no DELETE, no change of the content columns or of
    a recorded approval, status moves only along the life cycle
    (:mod:`service.registry.lifecycle`), and approved / active / superseded need a reviewer
    other than ``created_by``. At most one version per network is active (partial index).
    Migration 0004 adds the QA verdict to the content and refuses to approve / activate a
    version whose verdict is not pass without a recorded override.
    """

    __tablename__ = "calibration_versions"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    network_id: Mapped[str] = mapped_column(ForeignKey("networks.id"), index=True)
    number: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default="candidate")
    kind: Mapped[str] = mapped_column(String(64))  # multilateration.selfcal | wmps.orientation
    job_id: Mapped[str | None] = mapped_column(String(32), unique=True)  # producing job
    parameters: Mapped[dict] = mapped_column(JSONType)  # engine calibration, less covariance
    parameter_names: Mapped[list] = mapped_column(JSONType)
    datum: Mapped[dict] = mapped_column(JSONType)
    variance_factor: Mapped[float | None] = mapped_column(Float)
    dof: Mapped[int | None] = mapped_column(Integer)
    residual_stats: Mapped[dict] = mapped_column(JSONType, default=dict)
    covariance: Mapped[bytes] = deferred(mapped_column(LargeBinary))  # little-endian float64
    covariance_shape: Mapped[list] = mapped_column(JSONType)
    covariance_dtype: Mapped[str] = mapped_column(String(16), default="<f8")
    covariance_sha256: Mapped[str] = mapped_column(String(64))
    inputs: Mapped[list] = mapped_column(JSONType)  # [{session_id, sha256}]
    solver: Mapped[dict] = mapped_column(JSONType)  # name, settings, software version
    content_sha256: Mapped[str] = mapped_column(String(64))
    created_by: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # The producing job's QA verdict ('pass' | 'fail'; null = not recorded) and the checks /
    # tolerances it was reached with, fixed at creation (content; migration 0004).
    qa_verdict: Mapped[str | None] = mapped_column(String(8))
    qa: Mapped[dict | None] = mapped_column(JSONType)
    reviewed_by: Mapped[str | None] = mapped_column(String(200))
    reviewed_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    review_meaning: Mapped[str | None] = mapped_column(Text)
    activated_by: Mapped[str | None] = mapped_column(String(200))
    activated_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    status_changed_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    status_changed_by: Mapped[str | None] = mapped_column(String(200))
    status_reason: Mapped[str | None] = mapped_column(Text)
    # Written reasons of a reviewer who approved / activated a version whose QA verdict is
    # not pass (null: no override was needed). The approval's is kept like the approval;
    # the activation's belongs to the latest activation.
    review_override: Mapped[str | None] = mapped_column(Text)
    activation_override: Mapped[str | None] = mapped_column(Text)

    __table_args__ = (
        UniqueConstraint("network_id", "number", name="network_number"),
        CheckConstraint(
            "status IN ('candidate', 'approved', 'active', 'superseded', 'rejected', 'retired')",
            name="status",
        ),
        # At most one active version per network, enforced by the database itself.
        Index("uq_calibration_versions_one_active", "network_id", unique=True,
              sqlite_where=text("status = 'active'"), postgresql_where=text("status = 'active'")),
    )


class AuditEvent(Base):
    """Append-only, hash-chained audit log: hash = SHA-256(prev_hash || canonical event)."""

    __tablename__ = "audit_events"

    seq: Mapped[int] = mapped_column(BigIntPK, primary_key=True, autoincrement=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    actor: Mapped[str] = mapped_column(String(200))
    action: Mapped[str] = mapped_column(String(64))
    subject_type: Mapped[str] = mapped_column(String(64))
    subject_id: Mapped[str] = mapped_column(String(64), index=True)
    network_id: Mapped[str | None] = mapped_column(String(64), index=True)
    before_sha256: Mapped[str | None] = mapped_column(String(64))
    after_sha256: Mapped[str | None] = mapped_column(String(64))
    details: Mapped[dict] = mapped_column(JSONType, default=dict)
    prev_hash: Mapped[str] = mapped_column(String(64))
    hash: Mapped[str] = mapped_column(String(64), unique=True)
    # the site of an event without a network (API keys; migration 0006); hashed when set
    site_id: Mapped[str | None] = mapped_column(String(64), index=True)


class AuditHead(Base):
    """One row: the chain's last sequence number and hash, locked to append."""

    __tablename__ = "audit_head"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    seq: Mapped[int] = mapped_column(BigInteger, default=0)
    hash: Mapped[str] = mapped_column(String(64))


class ApiKey(Base):
    """An API key: only its SHA-256 is stored (the key is shown once, at creation).

    A key is ``lvmcal_<id>_<secret>``; ``id`` finds the row, the hash of the whole key is
    compared in constant time. Revoked or expired keys are refused (401). Once any key
    exists the service needs a key on every request but liveness and readiness.
    """

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    site_id: Mapped[str] = mapped_column(String(64), index=True)
    name: Mapped[str] = mapped_column(String(200))  # the actor (normalised)
    roles: Mapped[list] = mapped_column(JSONType)
    key_sha256: Mapped[str] = mapped_column(String(64))
    created_by: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    revoked_by: Mapped[str | None] = mapped_column(String(200))



RUNNER_KINDS = ("embedded", "celery")
RUNNER_ROLES = ("jobs", "reports", "all")


class Runner(Base):
    """A worker process that is (or was) running: its heartbeat, refreshed every
    ``heartbeat_s`` from a thread of the process (:mod:`workers.heartbeat`; migration 0009).
    Readiness needs a job runner (role jobs or all) that beat within ``stale_after_s``. A
    runner that exits cleanly deletes its row (or marks it stopped); a killed one leaves a
    stale row, pruned after an hour by the next runner that starts."""

    __tablename__ = "runners"

    id: Mapped[str] = mapped_column(String(200), primary_key=True)  # embedded:host:pid ...
    kind: Mapped[str] = mapped_column(String(16))  # embedded | celery
    role: Mapped[str] = mapped_column(String(16))  # jobs | reports | all
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    heartbeat_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    stopped_at: Mapped[datetime | None] = mapped_column(UTCDateTime())

    __table_args__ = (
        CheckConstraint("kind IN ('embedded', 'celery')", name="kind"),
        CheckConstraint("role IN ('jobs', 'reports', 'all')", name="role"),
        Index("ix_runners_role_heartbeat_at", "role", "heartbeat_at"),
    )

# webhook subscriptions and deliveries (their own module; part of the same metadata)
from service.db import webhook_models as _webhook_models  # noqa: E402,F401


class ConsoleSession(Base):
    """A signed-in web console session (migration 0010; :mod:`service.console.auth`).

    The browser holds a random token in an HttpOnly cookie; the row is found by the token's
    SHA-256 (``id``), so the database never holds a usable token. The session acts as the
    API key it was opened with: a revoked or expired key ends it at the next request. It
    ends when signed out (``ended_at``), ``expires_at`` passes (absolute lifetime) or it is
    idle longer than the console's idle timeout (``last_seen_at``).
    """

    __tablename__ = "console_sessions"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)  # sha256(token) hex
    key_id: Mapped[str] = mapped_column(ForeignKey("api_keys.id"), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    last_seen_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime())
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
