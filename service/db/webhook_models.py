"""Webhook tables: subscriptions, deliveries (the outbox) and the attempts of each delivery.

Migration 0007 creates them; :mod:`service.webhooks` explains how they are used. A delivery
is one event for one subscription. Its ``id`` (``msg_<hex>``) is the Standard Webhooks
``webhook-id`` header, the same on every attempt, and its ``body`` is stored exactly as it
is signed and sent. Times are timezone-aware UTC.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import CheckConstraint, ForeignKey, Index, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from service.db.base import Base
from service.db.models import BigIntPK, JSONType, UTCDateTime, new_id, utcnow

DELIVERY_STATUSES = ("pending", "delivering", "succeeded", "failed", "cancelled")
ATTEMPT_OUTCOMES = ("sending", "succeeded", "failed", "lease_expired")


def new_message_id() -> str:
    """A delivery id, ``msg_`` + 32 hex digits (the ``webhook-id`` header)."""
    return f"msg_{new_id()}"


class WebhookSubscription(Base):
    """An endpoint of a network that receives signed events.

    ``secret`` (``whsec_<base64>``) is kept to sign every delivery (HMAC-SHA256: the
    signer needs the secret itself); the API shows it once, at creation. ``event_types``
    null = every type. Deleting sets ``deleted_at`` (the row and its log stay; pending
    deliveries are cancelled).
    """

    __tablename__ = "webhook_subscriptions"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    network_id: Mapped[str] = mapped_column(ForeignKey("networks.id"), index=True)
    url: Mapped[str] = mapped_column(String(2000))
    event_types: Mapped[list | None] = mapped_column(JSONType)
    description: Mapped[str | None] = mapped_column(Text)
    secret: Mapped[str] = mapped_column(String(100))
    created_by: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    deleted_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    deleted_by: Mapped[str | None] = mapped_column(String(200))


class WebhookDelivery(Base):
    """One event to send to one subscription: pending -> delivering -> succeeded, or back
    to pending (retry with back-off) until ``max_attempts``, then failed; cancelled when
    its subscription is deleted.

    ``delivering`` holds a lease (``lease_owner``, ``lease_expires_at``) that the sending
    worker renews; a lease that expired makes the delivery due again. ``event_key`` (the
    audit event, or the version for drift) is unique per subscription, so an event is
    never enqueued twice.
    """

    __tablename__ = "webhook_deliveries"

    id: Mapped[str] = mapped_column(String(40), primary_key=True, default=new_message_id)
    subscription_id: Mapped[str] = mapped_column(ForeignKey("webhook_subscriptions.id"))
    network_id: Mapped[str] = mapped_column(String(64), index=True)
    event_type: Mapped[str] = mapped_column(String(64))
    event_key: Mapped[str] = mapped_column(String(100))
    body: Mapped[str] = mapped_column(Text)
    status: Mapped[str] = mapped_column(String(16), default="pending")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer)
    next_attempt_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    lease_owner: Mapped[str | None] = mapped_column(String(200))
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    last_status_code: Mapped[int | None] = mapped_column(Integer)
    last_error: Mapped[str | None] = mapped_column(Text)
    delivered_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    __table_args__ = (
        UniqueConstraint("subscription_id", "event_key"),
        CheckConstraint("status IN ('pending', 'delivering', 'succeeded', 'failed', "
                        "'cancelled')", name="status"),
        Index("ix_webhook_deliveries_status_next_attempt_at", "status", "next_attempt_at"),
        Index("ix_webhook_deliveries_subscription_id_created_at", "subscription_id",
              "created_at"),
    )


class WebhookAttempt(Base):
    """One try of a delivery: ``sending`` while under way, then succeeded (2xx), failed
    (other status, connection error, timeout) or lease_expired (its worker died)."""

    __tablename__ = "webhook_attempts"

    id: Mapped[int] = mapped_column(BigIntPK, primary_key=True, autoincrement=True)
    delivery_id: Mapped[str] = mapped_column(ForeignKey("webhook_deliveries.id"))
    number: Mapped[int] = mapped_column(Integer)
    worker: Mapped[str] = mapped_column(String(200))
    started_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    outcome: Mapped[str] = mapped_column(String(16), default="sending")
    status_code: Mapped[int | None] = mapped_column(Integer)
    error: Mapped[str | None] = mapped_column(Text)

    __table_args__ = (UniqueConstraint("delivery_id", "number"),)
