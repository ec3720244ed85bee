"""calibration version life cycle: one active version per network, permanent records

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14 09:00:00

* ``calibration_versions.status_changed_by``: who made the last status change (reject,
  retire, supersede) -- approvals keep their own ``reviewed_by / reviewed_at / meaning``.
* ``uq_calibration_versions_one_active``: a partial unique index on (network_id) WHERE
  status = 'active' -- at most one active version per network at any moment.
* A guard trigger (SQLite and PostgreSQL) that makes a version a permanent quality record:
  DELETE is refused; the calibration content (parameters, covariance, hashes, provenance,
  creator) can never be updated; an approval, once recorded, cannot be rewritten; the status
  may only move along the life cycle; and a version can only be approved / active /
  superseded with a reviewer recorded who is not its creator (four eyes).
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Columns fixed at creation. Lifecycle columns (status, reviewed_*, activated_*,
# status_changed_*, status_reason) are the only ones an UPDATE may touch.
IMMUTABLE = ("id", "network_id", "number", "kind", "job_id", "parameters", "parameter_names",
             "datum", "variance_factor", "dof", "residual_stats", "covariance",
             "covariance_shape", "covariance_dtype", "covariance_sha256", "inputs", "solver",
             "content_sha256", "created_by", "created_at")
REVIEW = ("reviewed_by", "reviewed_at", "review_meaning")
# Legal status moves (superseded -> active is a roll-back to an already approved version).
TRANSITIONS = ("candidate>approved", "candidate>rejected", "approved>rejected",
               "approved>active", "active>superseded", "superseded>active",
               "approved>retired", "active>retired", "superseded>retired")
REVIEWED = ("approved", "active", "superseded")


def _in(values: Sequence[str]) -> str:
    return "(" + ", ".join(f"'{v}'" for v in values) + ")"


def _pg_guard() -> str:
    changed = " OR ".join(f"NEW.{c} IS DISTINCT FROM OLD.{c}" for c in IMMUTABLE)
    review = " OR ".join(f"NEW.{c} IS DISTINCT FROM OLD.{c}" for c in REVIEW)
    return f"""
CREATE FUNCTION calibration_versions_guard() RETURNS trigger AS $$
BEGIN
    IF TG_OP = 'DELETE' THEN
        RAISE EXCEPTION 'calibration versions are permanent records (DELETE refused)'
            USING ERRCODE = 'insufficient_privilege';
    END IF;
    IF TG_OP = 'UPDATE' THEN
        IF {changed} THEN
            RAISE EXCEPTION 'calibration version content is immutable'
                USING ERRCODE = 'insufficient_privilege';
        END IF;
        IF OLD.reviewed_by IS NOT NULL AND ({review}) THEN
            RAISE EXCEPTION 'a recorded approval cannot be rewritten'
                USING ERRCODE = 'insufficient_privilege';
        END IF;
        IF NEW.status IS DISTINCT FROM OLD.status
           AND (OLD.status || '>' || NEW.status) NOT IN {_in(TRANSITIONS)} THEN
            RAISE EXCEPTION 'illegal calibration version transition % -> %',
                OLD.status, NEW.status USING ERRCODE = 'check_violation';
        END IF;
    END IF;
    IF NEW.status IN {_in(REVIEWED)}
       AND (NEW.reviewed_by IS NULL OR NEW.reviewed_by = NEW.created_by) THEN
        RAISE EXCEPTION 'a % version needs an approval by someone other than its creator',
            NEW.status USING ERRCODE = 'check_violation';
    END IF;
    RETURN NEW;
END;
$$ LANGUAGE plpgsql;
CREATE TRIGGER calibration_versions_guard BEFORE INSERT OR UPDATE OR DELETE
    ON calibration_versions FOR EACH ROW EXECUTE FUNCTION calibration_versions_guard();
"""


def _sqlite_guards() -> list[str]:
    changed = " OR ".join(f"NEW.{c} IS NOT OLD.{c}" for c in IMMUTABLE)
    review = " OR ".join(f"NEW.{c} IS NOT OLD.{c}" for c in REVIEW)
    four_eyes = (f"NEW.status IN {_in(REVIEWED)} AND "
                 "(NEW.reviewed_by IS NULL OR NEW.reviewed_by = NEW.created_by)")
    abort = "BEGIN SELECT RAISE(ABORT, '{msg}'); END"
    return [
        "CREATE TRIGGER calibration_versions_no_delete BEFORE DELETE ON calibration_versions "
        + abort.format(msg="calibration versions are permanent records (DELETE refused)"),
        f"CREATE TRIGGER calibration_versions_immutable BEFORE UPDATE ON calibration_versions "
        f"WHEN {changed} "
        + abort.format(msg="calibration version content is immutable"),
        f"CREATE TRIGGER calibration_versions_review_kept BEFORE UPDATE ON calibration_versions "
        f"WHEN OLD.reviewed_by IS NOT NULL AND ({review}) "
        + abort.format(msg="a recorded approval cannot be rewritten"),
        "CREATE TRIGGER calibration_versions_transition BEFORE UPDATE ON calibration_versions "
        "WHEN NEW.status IS NOT OLD.status "
        f"AND (OLD.status || '>' || NEW.status) NOT IN {_in(TRANSITIONS)} "
        + abort.format(msg="illegal calibration version transition"),
        "CREATE TRIGGER calibration_versions_four_eyes_update BEFORE UPDATE ON "
        f"calibration_versions WHEN {four_eyes} "
        + abort.format(msg="version needs an approval by someone other than its creator"),
        "CREATE TRIGGER calibration_versions_four_eyes_insert BEFORE INSERT ON "
        f"calibration_versions WHEN {four_eyes} "
        + abort.format(msg="version needs an approval by someone other than its creator"),
    ]


_SQLITE_TRIGGERS = ("no_delete", "immutable", "review_kept", "transition",
                    "four_eyes_update", "four_eyes_insert")


def upgrade() -> None:
    with op.batch_alter_table("calibration_versions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("status_changed_by", sa.String(length=200), nullable=True))
        batch_op.create_index("uq_calibration_versions_one_active", ["network_id"], unique=True,
                              sqlite_where=sa.text("status = 'active'"),
                              postgresql_where=sa.text("status = 'active'"))
    if op.get_bind().dialect.name == "postgresql":
        op.execute(_pg_guard())
    else:
        for stmt in _sqlite_guards():
            op.execute(stmt)


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS calibration_versions_guard ON calibration_versions")
        op.execute("DROP FUNCTION IF EXISTS calibration_versions_guard()")
    else:
        for name in _SQLITE_TRIGGERS:
            op.execute(f"DROP TRIGGER IF EXISTS calibration_versions_{name}")
    with op.batch_alter_table("calibration_versions", schema=None) as batch_op:
        batch_op.drop_index("uq_calibration_versions_one_active",
                            sqlite_where=sa.text("status = 'active'"),
                            postgresql_where=sa.text("status = 'active'"))
        batch_op.drop_column("status_changed_by")
