"""Change protected rows the way an intruder with database superuser rights could."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import text

from service.db.engine import get_engine

Statement = str | tuple[str, dict[str, Any]]


def tamper(tables: str | Sequence[str], sql: Statement | Sequence[Statement],
           **params) -> None:
    """Run ``sql`` (one statement, or a list of statements / (statement, params) pairs) in
    one transaction around the guard triggers of ``tables`` (PostgreSQL: replica role, which
    skips every trigger, TRUNCATE triggers included; SQLite: drop the tables' triggers and
    re-create them). ``params`` go with plain-string statements."""
    tables = (tables,) if isinstance(tables, str) else tuple(tables)
    stmts = [sql] if isinstance(sql, str | tuple) else list(sql)
    stmts = [(s, params) if isinstance(s, str) else s for s in stmts]
    eng = get_engine()
    with eng.begin() as c:
        if eng.dialect.name == "postgresql":
            c.execute(text("SET LOCAL session_replication_role = replica"))
            for stmt, p in stmts:
                c.execute(text(stmt), p)
            return
        ddl = c.execute(text("SELECT name, sql FROM sqlite_master WHERE type = 'trigger' "
                             "AND tbl_name IN (" + ", ".join(f"'{t}'" for t in tables) + ")")
                        ).all()
        for name, _ in ddl:
            c.execute(text(f'DROP TRIGGER "{name}"'))
        for stmt, p in stmts:
            c.execute(text(stmt), p)
        for _, create in ddl:
            c.execute(text(create))
