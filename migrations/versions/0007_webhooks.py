"""webhooks: per-network subscriptions, a deliveries outbox and the attempts log

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-15 12:00:00

* ``webhook_subscriptions``: an endpoint URL of a network, the event types it wants (null =
  all), its signing secret (Standard Webhooks ``whsec_...``), soft-deleted (``deleted_at``).
* ``webhook_deliveries``: one event for one subscription, written in the transaction of the
  change it reports (with its audit event); ``id`` is the ``webhook-id`` header, ``body``
  the signed JSON. Status pending -> delivering (a renewed lease) -> succeeded | failed |
  cancelled; ``next_attempt_at`` schedules retries. (subscription_id, event_key) is unique.
* ``webhook_attempts``: every try of a delivery, numbered 1, 2, ... with its worker, HTTP
  status or error; ``lease_expired`` when its worker died while sending.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    json_type = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")
    when = sa.DateTime(timezone=True)
    op.create_table(
        "webhook_subscriptions",
        sa.Column("id", sa.String(length=32), primary_key=True),
        sa.Column("network_id", sa.String(length=64), sa.ForeignKey(
            "networks.id", name="fk_webhook_subscriptions_network_id_networks"),
            nullable=False),
        sa.Column("url", sa.String(length=2000), nullable=False),
        sa.Column("event_types", json_type, nullable=True),
        sa.Column("description", sa.Text(), nullable=True),
        sa.Column("secret", sa.String(length=100), nullable=False),
        sa.Column("created_by", sa.String(length=200), nullable=False),
        sa.Column("created_at", when, nullable=False),
        sa.Column("deleted_at", when, nullable=True),
        sa.Column("deleted_by", sa.String(length=200), nullable=True),
    )
    op.create_index("ix_webhook_subscriptions_network_id", "webhook_subscriptions",
                    ["network_id"])
    op.create_table(
        "webhook_deliveries",
        sa.Column("id", sa.String(length=40), primary_key=True),
        sa.Column("subscription_id", sa.String(length=32), sa.ForeignKey(
            "webhook_subscriptions.id",
            name="fk_webhook_deliveries_subscription_id_webhook_subscriptions"),
            nullable=False),
        sa.Column("network_id", sa.String(length=64), nullable=False),
        sa.Column("event_type", sa.String(length=64), nullable=False),
        sa.Column("event_key", sa.String(length=100), nullable=False),
        sa.Column("body", sa.Text(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("max_attempts", sa.Integer(), nullable=False),
        sa.Column("next_attempt_at", when, nullable=True),
        sa.Column("lease_owner", sa.String(length=200), nullable=True),
        sa.Column("lease_expires_at", when, nullable=True),
        sa.Column("last_status_code", sa.Integer(), nullable=True),
        sa.Column("last_error", sa.Text(), nullable=True),
        sa.Column("delivered_at", when, nullable=True),
        sa.Column("created_at", when, nullable=False),
        sa.UniqueConstraint("subscription_id", "event_key",
                            name="uq_webhook_deliveries_subscription_id"),
        sa.CheckConstraint("status IN ('pending', 'delivering', 'succeeded', 'failed', "
                           "'cancelled')", name="ck_webhook_deliveries_status"),
    )
    op.create_index("ix_webhook_deliveries_network_id", "webhook_deliveries", ["network_id"])
    op.create_index("ix_webhook_deliveries_status_next_attempt_at", "webhook_deliveries",
                    ["status", "next_attempt_at"])
    op.create_index("ix_webhook_deliveries_subscription_id_created_at", "webhook_deliveries",
                    ["subscription_id", "created_at"])
    op.create_table(
        "webhook_attempts",
        sa.Column("id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
                  primary_key=True, autoincrement=True),
        sa.Column("delivery_id", sa.String(length=40), sa.ForeignKey(
            "webhook_deliveries.id", name="fk_webhook_attempts_delivery_id_webhook_deliveries"),
            nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("worker", sa.String(length=200), nullable=False),
        sa.Column("started_at", when, nullable=False),
        sa.Column("finished_at", when, nullable=True),
        sa.Column("outcome", sa.String(length=16), nullable=False),
        sa.Column("status_code", sa.Integer(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.UniqueConstraint("delivery_id", "number", name="uq_webhook_attempts_delivery_id"),
    )


def downgrade() -> None:
    op.drop_table("webhook_attempts")
    for name in ("ix_webhook_deliveries_subscription_id_created_at",
                 "ix_webhook_deliveries_status_next_attempt_at",
                 "ix_webhook_deliveries_network_id"):
        op.drop_index(name, table_name="webhook_deliveries")
    op.drop_table("webhook_deliveries")
    op.drop_index("ix_webhook_subscriptions_network_id", table_name="webhook_subscriptions")
    op.drop_table("webhook_subscriptions")
