"""runner heartbeats: the worker processes that are running, for readiness

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-16 10:00:00

* ``runners``: one row per worker process (embedded runner or Celery worker main process),
  id = its name (``embedded:<host>:<pid>``, ``celery:<nodename>``), kind, role (jobs |
  reports | all), host, pid, started_at and ``heartbeat_at``, refreshed every
  ``heartbeat_s`` by a thread of the process (:mod:`workers.heartbeat`). Readiness needs a
  job runner that beat within ``stale_after_s``. A runner that exits cleanly deletes its
  row (``stopped_at`` when it may not delete); killed runners' rows go stale and are pruned.
* PostgreSQL: the application role (``LVMCAL_DB_APP_ROLE``, default ``lvmcal_app``) gets
  SELECT, INSERT, UPDATE on the new table through the default privileges of migration 0008,
  and here DELETE on this table only (runner rows are not records: no guard, no audit).
"""

import os
import re
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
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
        "runners",
        sa.Column("id", sa.String(length=200), primary_key=True),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("role", sa.String(length=16), nullable=False),
        sa.Column("host", sa.String(length=255), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=False),
        sa.Column("started_at", when, nullable=False),
        sa.Column("heartbeat_at", when, nullable=False),
        sa.Column("stopped_at", when, nullable=True),
        sa.CheckConstraint("kind IN ('embedded', 'celery')", name="ck_runners_kind"),
        sa.CheckConstraint("role IN ('jobs', 'reports', 'all')", name="ck_runners_role"),
    )
    op.create_index("ix_runners_role_heartbeat_at", "runners", ["role", "heartbeat_at"])
    if op.get_bind().dialect.name == "postgresql":
        role = _app_role()
        if role and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_$]{0,62}", role):
            schema = op.get_bind().exec_driver_sql("SELECT current_schema()").scalar()
            op.execute(f'GRANT SELECT, INSERT, UPDATE, DELETE ON "{schema}".runners '
                       f'TO "{role}"')


def downgrade() -> None:
    op.drop_index("ix_runners_role_heartbeat_at", table_name="runners")
    op.drop_table("runners")
