"""keys, roles and sites: hashed API keys, and every network belongs to a site

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15 10:30:00

* ``api_keys``: one row per key (``lvmcal_<id>_<secret>``); only the SHA-256 of the key is
  stored, with its site, the actor name it acts as, its roles, and optional expiry and
  revocation. Once any row exists every request but liveness and readiness needs a key.
* ``networks.site_id``: the plant / tenant a network belongs to. Keys of another site see
  neither the network nor its sessions, jobs, versions, reports and audit events (404).
  Networks created before this migration belong to site ``default``.
* ``audit_events.site_id``: the site of events that have no network (key creation and
  revocation). Hashed into the event only when set, so earlier events verify unchanged.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    json_type = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")
    op.create_table(
        "api_keys",
        sa.Column("id", sa.String(length=32), primary_key=True),
        sa.Column("site_id", sa.String(length=64), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("roles", json_type, nullable=False),
        sa.Column("key_sha256", sa.String(length=64), nullable=False),
        sa.Column("created_by", sa.String(length=200), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("expires_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("revoked_by", sa.String(length=200), nullable=True),
    )
    op.create_index("ix_api_keys_site_id", "api_keys", ["site_id"])
    op.add_column("networks", sa.Column("site_id", sa.String(length=64), nullable=False,
                                        server_default="default"))
    op.create_index("ix_networks_site_id", "networks", ["site_id"])
    op.add_column("audit_events", sa.Column("site_id", sa.String(length=64), nullable=True))
    op.create_index("ix_audit_events_site_id", "audit_events", ["site_id"])


def downgrade() -> None:
    op.drop_index("ix_audit_events_site_id", table_name="audit_events")
    with op.batch_alter_table("audit_events") as b:
        b.drop_column("site_id")
    op.drop_index("ix_networks_site_id", table_name="networks")
    with op.batch_alter_table("networks") as b:
        b.drop_column("site_id")
    op.drop_index("ix_api_keys_site_id", table_name="api_keys")
    op.drop_table("api_keys")
