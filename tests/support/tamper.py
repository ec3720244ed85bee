"""Change protected rows the way an intruder with database superuser rights could."""

from __future__ import annotations

from sqlalchemy import text

from service.db.engine import get_engine


def tamper(table: str, sql: str, **params) -> None:
    """Run ``sql`` around the guard triggers of ``table`` (PostgreSQL: replica role;
    SQLite: drop the table's triggers and re-create them)."""
    eng = get_engine()
    with eng.begin() as c:
        if eng.dialect.name == "postgresql":
            c.execute(text("SET LOCAL session_replication_role = replica"))
            c.execute(text(sql), params)
            return
        ddl = c.execute(text("SELECT name, sql FROM sqlite_master WHERE type = 'trigger' "
                             "AND tbl_name = :t"), {"t": table}).all()
        for name, _ in ddl:
            c.execute(text(f'DROP TRIGGER "{name}"'))
        c.execute(text(sql), params)
        for _, create in ddl:
            c.execute(text(create))
