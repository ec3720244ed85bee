"""Request dependencies: one database transaction per request, committed by the dependency
(use cases never commit), rolled back on any error."""

from __future__ import annotations

from collections.abc import Iterator

from sqlalchemy.orm import Session

from service.db.engine import get_sessionmaker


def db_session() -> Iterator[Session]:
    session = get_sessionmaker()()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()
