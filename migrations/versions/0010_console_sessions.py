"""console sessions: signed-in browser sessions of the web console

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-17 10:00:00

* ``console_sessions``: one row per sign-in (:mod:`service.console.auth`). ``id`` is the
  SHA-256 of the random token the browser keeps in an HttpOnly cookie (the token itself is
  never stored); ``key_id`` the API key it was opened with (its roles and site apply, and
  revoking the key ends the session); ``expires_at`` the absolute end, ``last_seen_at`` for
  the idle timeout, ``ended_at`` when signed out.
* PostgreSQL: the application role gets SELECT, INSERT, UPDATE through the default
  privileges of migration 0008, and here DELETE (pruning ended sessions; they are not
  records: no guard, no audit).
"""

import os
import re
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _app_role() -> str | None:
    role = os.environ.get("LVMCAL_DB_APP_ROLE", "lvmcal_app")
    found = op.get_bind().exec_driver_sql("SELECT 1 FROM pg_roles WHERE rolname = %(r)s",
                                          {"r": role}).scalar()
    return role if found else None


def upgrade() -> None:
    when = sa.DateTime(timezone=True)
    op.create_table(
        "console_sessions",
        sa.Column("id", sa.String(length=64), primary_key=True),
        sa.Column("key_id", sa.String(length=32), sa.ForeignKey(
            "api_keys.id", name="fk_console_sessions_key_id_api_keys"), nullable=False),
        sa.Column("created_at", when, nullable=False),
        sa.Column("last_seen_at", when, nullable=False),
        sa.Column("expires_at", when, nullable=False),
        sa.Column("ended_at", when, nullable=True),
    )
    op.create_index("ix_console_sessions_key_id", "console_sessions", ["key_id"])
    if op.get_bind().dialect.name == "postgresql":
        role = _app_role()
        if role and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_$]{0,62}", role):
            schema = op.get_bind().exec_driver_sql("SELECT current_schema()").scalar()
            op.execute(f'GRANT SELECT, INSERT, UPDATE, DELETE ON "{schema}".console_sessions '
                       f'TO "{role}"')


def downgrade() -> None:
    op.drop_index("ix_console_sessions_key_id", table_name="console_sessions")
    op.drop_table("console_sessions")
