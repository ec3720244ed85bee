"""reports off the job's critical path: the rendering of a job's documents is its own work item

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15 10:00:00

A job is ``succeeded`` as soon as its result, its calibration version (if any) and its JSON
QA report (the verdict) commit. Its HTML / PDF documents, and those of the version it
created, are rendered afterwards by any worker, claimed like a job:

* ``jobs.report_status``: null while the job has not succeeded; then ``pending`` ->
  ``rendering`` -> ``ready``, or ``failed`` (retried with back-off up to the job's
  ``max_attempts``; a failed rendering never loses the verdict, which is already stored);
* ``jobs.report_attempts``, ``jobs.report_claimed_at`` (a rendering worker that went silent
  for ``stale_after_s`` leaves the item to the next), ``jobs.report_error``.

Jobs that succeeded before this migration rendered their documents inline: ``ready``.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    json_type = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")
    op.add_column("jobs", sa.Column("report_status", sa.String(length=16), nullable=True))
    op.add_column("jobs", sa.Column("report_attempts", sa.Integer(), nullable=False,
                                    server_default="0"))
    op.add_column("jobs", sa.Column("report_claimed_at", sa.DateTime(timezone=True),
                                    nullable=True))
    op.add_column("jobs", sa.Column("report_error", json_type, nullable=True))
    op.create_index("ix_jobs_report_status", "jobs", ["report_status"])
    op.execute("UPDATE jobs SET report_status = 'ready' WHERE status = 'succeeded'")


def downgrade() -> None:
    op.drop_index("ix_jobs_report_status", table_name="jobs")
    for col in ("report_error", "report_claimed_at", "report_attempts", "report_status"):
        op.drop_column("jobs", col)
