"""models.py and the migrations agree (alembic autogenerate compare); 0002 is reversible."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect

from service.db import models
from service.db.base import Base
from service.db.engine import get_engine, make_engine
from tests.conftest import ROOT


def test_models_match_the_migrated_schema(env):
    with get_engine().connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(ctx, Base.metadata) == []
        idx = {i["name"]: i for i in inspect(conn).get_indexes("calibration_versions")}
        assert idx["uq_calibration_versions_one_active"]["unique"]


def test_0002_downgrades_and_upgrades(tmp_path):
    from alembic import command
    from alembic.config import Config

    url = f"sqlite:///{tmp_path / 'roundtrip.sqlite3'}"
    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.attributes.update(url=url, skip_logging=True)
    command.upgrade(cfg, "head")
    command.downgrade(cfg, "0001")
    eng = make_engine(url)
    try:
        with eng.connect() as conn:
            cols = {c["name"] for c in inspect(conn).get_columns("calibration_versions")}
            assert "status_changed_by" not in cols
            assert not [r for r in conn.exec_driver_sql(
                "SELECT name FROM sqlite_master WHERE type = 'trigger' "
                "AND name LIKE 'calibration_versions_%'")]
    finally:
        eng.dispose()
    command.upgrade(cfg, "head")
    eng = make_engine(url)
    try:
        with eng.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            assert compare_metadata(ctx, Base.metadata) == []
    finally:
        eng.dispose()


@pytest.mark.parametrize("name", ["uq_calibration_versions_one_active"])
def test_partial_index_is_declared_in_the_model(name):
    idx = {i.name: i for i in models.CalibrationVersion.__table__.indexes}[name]
    assert idx.unique and "status = 'active'" in str(idx.dialect_options["sqlite"]["where"])
