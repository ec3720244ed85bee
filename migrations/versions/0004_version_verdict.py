"""one verdict per computation: the QA verdict travels with the calibration version

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15 09:00:00

* ``calibration_versions.qa_verdict`` ('pass' | 'fail'; null = not recorded, e.g. versions
  created before this migration) and ``calibration_versions.qa`` (the producing job's
  checks, verdict and tolerances): part of the immutable content, like the parameters.
* ``calibration_versions.review_override`` / ``activation_override``: the written reason of
  a reviewer who approved / activated a version whose verdict is not pass. The approval's
  override is kept like the approval (it cannot be rewritten).
* ``artifacts.version_state_at``: the version's ``status_changed_at`` a version document was
  rendered for; a document whose value differs is stale and is re-rendered.
* The guard trigger of migration 0002 is extended: the new content columns are immutable,
  and the database itself refuses a move into ``approved`` / ``active`` of a version whose
  verdict is not pass unless the override is recorded in the same UPDATE.

No data is rewritten: versions created before this migration keep ``qa_verdict`` null, so
approving or activating them needs an override (their verdict was never recorded).
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

IMMUTABLE_0002 = ("id", "network_id", "number", "kind", "job_id", "parameters",
                  "parameter_names", "datum", "variance_factor", "dof", "residual_stats",
                  "covariance", "covariance_shape", "covariance_dtype", "covariance_sha256",
                  "inputs", "solver", "content_sha256", "created_by", "created_at")
REVIEW_0002 = ("reviewed_by", "reviewed_at", "review_meaning")
IMMUTABLE = (*IMMUTABLE_0002, "qa_verdict", "qa")
REVIEW = (*REVIEW_0002, "review_override")
TRANSITIONS = ("candidate>approved", "candidate>rejected", "approved>rejected",
               "approved>active", "active>superseded", "superseded>active",
               "approved>retired", "active>retired", "superseded>retired")
REVIEWED = ("approved", "active", "superseded")
NOT_PASS = "(NEW.qa_verdict IS NULL OR NEW.qa_verdict <> 'pass')"
GATE_APPROVE = ("NEW.status = 'approved' AND OLD.status = 'candidate' AND "
                f"{NOT_PASS} AND NEW.review_override IS NULL")
GATE_ACTIVATE = ("NEW.status = 'active' AND OLD.status <> 'active' AND "
                 f"{NOT_PASS} AND NEW.activation_override IS NULL")
GATE_MSG = "a version whose QA verdict is not pass needs a recorded override"


def _in(values: Sequence[str]) -> str:
    return "(" + ", ".join(f"'{v}'" for v in values) + ")"


def _pg_guard(immutable: Sequence[str], review: Sequence[str], gate: bool) -> str:
    changed = " OR ".join(f"NEW.{c} IS DISTINCT FROM OLD.{c}" for c in immutable)
    reviewed = " OR ".join(f"NEW.{c} IS DISTINCT FROM OLD.{c}" for c in review)
    gates = f"""
        IF ({GATE_APPROVE}) OR ({GATE_ACTIVATE}) THEN
            RAISE EXCEPTION '{GATE_MSG} (% -> %)', OLD.status, NEW.status
                USING ERRCODE = 'check_violation';
        END IF;""" if gate else ""
    return f"""
CREATE OR REPLACE FUNCTION calibration_versions_guard() RETURNS trigger AS $$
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
        IF OLD.reviewed_by IS NOT NULL AND ({reviewed}) THEN
            RAISE EXCEPTION 'a recorded approval cannot be rewritten'
                USING ERRCODE = 'insufficient_privilege';
        END IF;
        IF NEW.status IS DISTINCT FROM OLD.status
           AND (OLD.status || '>' || NEW.status) NOT IN {_in(TRANSITIONS)} THEN
            RAISE EXCEPTION 'illegal calibration version transition % -> %',
                OLD.status, NEW.status USING ERRCODE = 'check_violation';
        END IF;{gates}
    END IF;
    IF NEW.status IN {_in(REVIEWED)}
       AND (NEW.reviewed_by IS NULL OR NEW.reviewed_by = NEW.created_by) THEN
        RAISE EXCEPTION 'a % version needs an approval by someone other than its creator',
            NEW.status USING ERRCODE = 'check_violation';
    END IF;
    RETURN NEW;
END;
$$ LANGUAGE plpgsql;
"""


_ABORT = "BEGIN SELECT RAISE(ABORT, '{msg}'); END"


def _sqlite_content_triggers(immutable: Sequence[str], review: Sequence[str]) -> list[str]:
    changed = " OR ".join(f"NEW.{c} IS NOT OLD.{c}" for c in immutable)
    reviewed = " OR ".join(f"NEW.{c} IS NOT OLD.{c}" for c in review)
    return [
        f"CREATE TRIGGER calibration_versions_immutable BEFORE UPDATE ON calibration_versions "
        f"WHEN {changed} " + _ABORT.format(msg="calibration version content is immutable"),
        f"CREATE TRIGGER calibration_versions_review_kept BEFORE UPDATE ON calibration_versions "
        f"WHEN OLD.reviewed_by IS NOT NULL AND ({reviewed}) "
        + _ABORT.format(msg="a recorded approval cannot be rewritten"),
    ]


def _sqlite_gate() -> str:
    return ("CREATE TRIGGER calibration_versions_verdict_gate BEFORE UPDATE ON "
            f"calibration_versions WHEN ({GATE_APPROVE}) OR ({GATE_ACTIVATE}) "
            + _ABORT.format(msg=GATE_MSG))


def _drop_sqlite_content_triggers() -> None:
    for name in ("immutable", "review_kept"):
        op.execute(f"DROP TRIGGER IF EXISTS calibration_versions_{name}")


def upgrade() -> None:
    json_type = sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), "postgresql")
    op.add_column("calibration_versions", sa.Column("qa_verdict", sa.String(length=8),
                                                    nullable=True))
    op.add_column("calibration_versions", sa.Column("qa", json_type, nullable=True))
    op.add_column("calibration_versions", sa.Column("review_override", sa.Text(), nullable=True))
    op.add_column("calibration_versions", sa.Column("activation_override", sa.Text(),
                                                    nullable=True))
    op.add_column("artifacts", sa.Column("version_state_at", sa.DateTime(timezone=True),
                                         nullable=True))
    if op.get_bind().dialect.name == "postgresql":
        op.execute(_pg_guard(IMMUTABLE, REVIEW, gate=True))
    else:
        _drop_sqlite_content_triggers()
        for stmt in [*_sqlite_content_triggers(IMMUTABLE, REVIEW), _sqlite_gate()]:
            op.execute(stmt)


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute(_pg_guard(IMMUTABLE_0002, REVIEW_0002, gate=False))
    else:
        op.execute("DROP TRIGGER IF EXISTS calibration_versions_verdict_gate")
        _drop_sqlite_content_triggers()
        for stmt in _sqlite_content_triggers(IMMUTABLE_0002, REVIEW_0002):
            op.execute(stmt)
    # SQLite >= 3.35 drops columns natively; no table is rebuilt (the triggers stay)
    op.drop_column("artifacts", "version_state_at")
    for col in ("activation_override", "review_override", "qa", "qa_verdict"):
        op.drop_column("calibration_versions", col)
