"""Uploaded sessions are immutable: their bytes, hash and identity cannot change or vanish.

Also widens sessions.content_type to 255 characters (multipart types carry a boundary).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14 02:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_CONTENT = ("raw", "sha256", "network_id", "kind", "content_type", "size_bytes")

_PG = f"""
CREATE FUNCTION sessions_refuse_change() RETURNS trigger AS $$
BEGIN
    IF TG_OP = 'DELETE' OR {" OR ".join(f"NEW.{c} IS DISTINCT FROM OLD.{c}" for c in _CONTENT)}
    THEN
        RAISE EXCEPTION 'sessions are kept verbatim (% refused)', TG_OP
            USING ERRCODE = 'insufficient_privilege';
    END IF;
    RETURN NEW;
END;
$$ LANGUAGE plpgsql;
CREATE TRIGGER sessions_immutable BEFORE UPDATE OR DELETE ON sessions
    FOR EACH ROW EXECUTE FUNCTION sessions_refuse_change();
"""


def upgrade() -> None:
    with op.batch_alter_table("sessions") as batch:
        batch.alter_column("content_type", type_=sa.String(255),
                           existing_type=sa.String(100), existing_nullable=False)
    if op.get_bind().dialect.name == "postgresql":
        op.execute(_PG)
        return
    op.execute(f"CREATE TRIGGER sessions_no_update BEFORE UPDATE OF {', '.join(_CONTENT)} "
               "ON sessions BEGIN SELECT RAISE(ABORT, 'sessions are kept verbatim'); END")
    op.execute("CREATE TRIGGER sessions_no_delete BEFORE DELETE ON sessions "
               "BEGIN SELECT RAISE(ABORT, 'sessions are kept verbatim'); END")


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS sessions_immutable ON sessions")
        op.execute("DROP FUNCTION IF EXISTS sessions_refuse_change()")
    else:
        op.execute("DROP TRIGGER IF EXISTS sessions_no_update")
        op.execute("DROP TRIGGER IF EXISTS sessions_no_delete")
    with op.batch_alter_table("sessions") as batch:
        batch.alter_column("content_type", type_=sa.String(100),
                           existing_type=sa.String(255), existing_nullable=False)
