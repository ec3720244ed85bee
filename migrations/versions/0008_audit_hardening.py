"""audit hardening: the chain head is guarded like the events, history cannot be truncated

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-15 14:00:00

* ``audit_head`` (SQLite and PostgreSQL): no DELETE, no second row; an UPDATE moves the head
  exactly one event forward, onto the stored event that links to the old head (NEW.seq =
  OLD.seq + 1, and event NEW.seq has prev_hash = OLD.hash and hash = NEW.hash). A head
  reset to the genesis, or rewound to an earlier event, is refused.
* ``audit_events``: an INSERT must be the event after the head (seq = head.seq + 1,
  prev_hash = head.hash); with the head guard, events can only be appended one by one.
* PostgreSQL: ``BEFORE TRUNCATE`` statement triggers refuse TRUNCATE of the history tables
  (row triggers do not see a TRUNCATE), for every role, the tables' owner included.
* DELETE is refused on networks, jobs, results and api_keys as it already is on audit
  events, sessions and calibration versions (SQLite and PostgreSQL).
* PostgreSQL roles (``deploy/postgres/roles.sql``): when the application role exists
  (``LVMCAL_DB_APP_ROLE``, default ``lvmcal_app``) it gets SELECT, INSERT, UPDATE on the
  tables (no UPDATE of audit events, no INSERT into the head, no DELETE, no TRUNCATE, no
  TRIGGER) and the sequences, now and on tables later migrations create. Migrations run as
  the owner role, which owns the tables and triggers; the application role owns neither,
  so it cannot disable or drop a trigger.

The hash chain itself becomes keyed (HMAC with a key outside the database) in the
application (:mod:`service.audit.chain`); nothing stored is rewritten here.
"""

import os
import re
from collections.abc import Sequence

from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

GENESIS = "0" * 64
#: tables no role may TRUNCATE (PostgreSQL)
HISTORY = ("audit_events", "audit_head", "networks", "sessions", "jobs", "results",
           "calibration_versions", "api_keys")
#: tables whose rows this migration makes permanent (the others of HISTORY already are,
#: by migrations 0001-0003; the head by its own guard)
NO_DELETE = ("networks", "jobs", "results", "api_keys")

_HEAD_MSG = ("audit_head moves only one event forward, onto the stored event that links "
             "to it")
_APPEND_MSG = "audit events are appended after the chain head only"

_PG = f"""
CREATE FUNCTION audit_head_guard() RETURNS trigger AS $$
BEGIN
    IF TG_OP = 'DELETE' THEN
        RAISE EXCEPTION 'audit_head is the chain head (DELETE refused)'
            USING ERRCODE = 'insufficient_privilege';
    END IF;
    IF TG_OP = 'INSERT' THEN
        IF EXISTS (SELECT 1 FROM audit_head) OR NEW.seq <> 0 OR NEW.hash <> '{GENESIS}' THEN
            RAISE EXCEPTION 'audit_head has one row, starting at the genesis (INSERT refused)'
                USING ERRCODE = 'insufficient_privilege';
        END IF;
        RETURN NEW;
    END IF;
    IF NEW.id IS DISTINCT FROM OLD.id OR NEW.seq IS DISTINCT FROM OLD.seq + 1
       OR NOT EXISTS (SELECT 1 FROM audit_events e WHERE e.seq = NEW.seq
                      AND e.prev_hash = OLD.hash AND e.hash = NEW.hash) THEN
        RAISE EXCEPTION '{_HEAD_MSG} (% -> % refused)', OLD.seq, NEW.seq
            USING ERRCODE = 'insufficient_privilege';
    END IF;
    RETURN NEW;
END;
$$ LANGUAGE plpgsql;
CREATE TRIGGER audit_head_guard BEFORE INSERT OR UPDATE OR DELETE ON audit_head
    FOR EACH ROW EXECUTE FUNCTION audit_head_guard();

CREATE FUNCTION audit_events_append_at_head() RETURNS trigger AS $$
DECLARE
    h record;
BEGIN
    SELECT seq, hash INTO h FROM audit_head WHERE id = 1;
    IF NOT FOUND OR NEW.seq IS DISTINCT FROM h.seq + 1 OR NEW.prev_hash IS DISTINCT FROM h.hash
    THEN
        RAISE EXCEPTION '{_APPEND_MSG} (event % refused)', NEW.seq
            USING ERRCODE = 'insufficient_privilege';
    END IF;
    RETURN NEW;
END;
$$ LANGUAGE plpgsql;
CREATE TRIGGER audit_events_append_at_head BEFORE INSERT ON audit_events
    FOR EACH ROW EXECUTE FUNCTION audit_events_append_at_head();

CREATE FUNCTION lvmcal_permanent_record() RETURNS trigger AS $$
BEGIN
    RAISE EXCEPTION '% rows are permanent records (% refused)', TG_TABLE_NAME, TG_OP
        USING ERRCODE = 'insufficient_privilege';
END;
$$ LANGUAGE plpgsql;
"""


def _abort(msg: str) -> str:
    return f"BEGIN SELECT RAISE(ABORT, '{msg}'); END"


_SQLITE = {
    "audit_head_no_delete": "BEFORE DELETE ON audit_head "
                            + _abort("audit_head is the chain head (DELETE refused)"),
    "audit_head_one_row": "BEFORE INSERT ON audit_head WHEN (SELECT count(*) FROM audit_head) "
                          f"> 0 OR NEW.seq IS NOT 0 OR NEW.hash IS NOT '{GENESIS}' "
                          + _abort("audit_head has one row, starting at the genesis"),
    "audit_head_one_step": "BEFORE UPDATE ON audit_head WHEN NEW.id IS NOT OLD.id "
                           "OR NEW.seq IS NOT OLD.seq + 1 OR NOT EXISTS (SELECT 1 FROM "
                           "audit_events e WHERE e.seq = NEW.seq AND e.prev_hash = OLD.hash "
                           "AND e.hash = NEW.hash) " + _abort(_HEAD_MSG),
    "audit_events_append_at_head": "BEFORE INSERT ON audit_events WHEN NEW.seq IS NOT "
                                   "(SELECT seq + 1 FROM audit_head WHERE id = 1) OR "
                                   "NEW.prev_hash IS NOT (SELECT hash FROM audit_head WHERE "
                                   "id = 1) " + _abort(_APPEND_MSG),
    **{f"{t}_no_delete": f"BEFORE DELETE ON {t} "
       + _abort(f"{t} rows are permanent records (DELETE refused)") for t in NO_DELETE},
}


def sqlite_triggers() -> dict[str, str]:
    """name -> CREATE TRIGGER statement of this migration's SQLite guards."""
    return {name: f"CREATE TRIGGER {name} {body}" for name, body in _SQLITE.items()}


def _ident(name: str) -> str:
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_$]{0,62}", name):
        raise ValueError(f"not a plain PostgreSQL role name: {name!r}")
    return f'"{name}"'


def app_role_grants(role: str, schema: str = "public") -> list[str]:
    """What the application role may do: read and write rows, never delete or truncate
    them, never change an audit event or add a head row; also on tables created later by
    the role running the migrations (the owner)."""
    r, s = _ident(role), _ident(schema)
    return [
        f"GRANT USAGE ON SCHEMA {s} TO {r}",
        f"REVOKE ALL ON ALL TABLES IN SCHEMA {s} FROM {r}",
        f"GRANT SELECT, INSERT, UPDATE ON ALL TABLES IN SCHEMA {s} TO {r}",
        f"REVOKE UPDATE ON {s}.audit_events FROM {r}",
        f"REVOKE INSERT ON {s}.audit_head FROM {r}",
        f"REVOKE INSERT, UPDATE ON {s}.alembic_version FROM {r}",
        f"GRANT USAGE, SELECT ON ALL SEQUENCES IN SCHEMA {s} TO {r}",
        f"ALTER DEFAULT PRIVILEGES IN SCHEMA {s} GRANT SELECT, INSERT, UPDATE ON TABLES TO {r}",
        f"ALTER DEFAULT PRIVILEGES IN SCHEMA {s} GRANT USAGE, SELECT ON SEQUENCES TO {r}",
    ]


def app_role_revokes(role: str, schema: str = "public") -> list[str]:
    r, s = _ident(role), _ident(schema)
    return [
        f"ALTER DEFAULT PRIVILEGES IN SCHEMA {s} REVOKE ALL ON TABLES FROM {r}",
        f"ALTER DEFAULT PRIVILEGES IN SCHEMA {s} REVOKE ALL ON SEQUENCES FROM {r}",
        f"REVOKE ALL ON ALL TABLES IN SCHEMA {s} FROM {r}",
        f"REVOKE ALL ON ALL SEQUENCES IN SCHEMA {s} FROM {r}",
        f"REVOKE USAGE ON SCHEMA {s} FROM {r}",
    ]


def _app_role() -> str | None:
    """The application role if it exists; refuses to migrate as that role."""
    role = os.environ.get("LVMCAL_DB_APP_ROLE", "lvmcal_app")
    bind = op.get_bind()
    me = bind.exec_driver_sql("SELECT current_user").scalar()
    if me == role:
        raise RuntimeError(f"migrations must run as the owner role, not as the application "
                           f"role {role!r} (deploy/postgres/roles.sql)")
    found = bind.exec_driver_sql("SELECT 1 FROM pg_roles WHERE rolname = %(r)s",
                                 {"r": role}).scalar()
    return role if found else None


def upgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        for stmt in sqlite_triggers().values():
            op.execute(stmt)
        return
    op.execute(_PG)
    for t in HISTORY:
        op.execute(f"CREATE TRIGGER {t}_no_truncate BEFORE TRUNCATE ON {t} "
                   "FOR EACH STATEMENT EXECUTE FUNCTION lvmcal_permanent_record()")
    for t in NO_DELETE:
        op.execute(f"CREATE TRIGGER {t}_no_delete BEFORE DELETE ON {t} "
                   "FOR EACH ROW EXECUTE FUNCTION lvmcal_permanent_record()")
    role = _app_role()
    if role:
        schema = op.get_bind().exec_driver_sql("SELECT current_schema()").scalar()
        for stmt in app_role_grants(role, schema):
            op.execute(stmt)


def downgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        for name in sqlite_triggers():
            op.execute(f"DROP TRIGGER IF EXISTS {name}")
        return
    for t in NO_DELETE:
        op.execute(f"DROP TRIGGER IF EXISTS {t}_no_delete ON {t}")
    for t in HISTORY:
        op.execute(f"DROP TRIGGER IF EXISTS {t}_no_truncate ON {t}")
    op.execute("DROP TRIGGER IF EXISTS audit_events_append_at_head ON audit_events")
    op.execute("DROP TRIGGER IF EXISTS audit_head_guard ON audit_head")
    for fn in ("lvmcal_permanent_record", "audit_events_append_at_head", "audit_head_guard"):
        op.execute(f"DROP FUNCTION IF EXISTS {fn}()")
    # grants to the application role stay (app_role_revokes lists how to take them back)
