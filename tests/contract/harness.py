"""What the contract runs share: the published document, the checks, a seeded database
(SQLite, or a fresh PostgreSQL database when ``LVMCAL_TEST_DATABASE_URL`` is set) and the
call that counts and checks one generated request."""

from __future__ import annotations

import collections
import uuid

import pytest
import schemathesis
from schemathesis.checks import not_a_server_error
from schemathesis.config import SchemathesisConfig
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.api.app import create_app
from service.api.examples import NETWORK_EXAMPLES, UPLOAD_EXAMPLES

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance]
SEED = 20261215
ROLES = ("submitter", "reviewer", "auditor", "admin")
#: operations whose documented answers include a 5xx: readiness answers 503 "not ready"
#: (no job runner runs beside these in-process runs); the status must still be documented
SERVER_ERRORS_DOCUMENTED = {("GET", "/v1/health/ready")}

APP = create_app()
SPEC = APP.openapi()


def make_schema(*, coverage: bool, max_examples: int):
    config = SchemathesisConfig.from_dict({
        "seed": SEED,
        "generation": {"max-examples": max_examples, "deterministic": True,
                       "database": "none", "with-security-parameters": False,
                       "no-shrink": True},
        "phases": {"stateful": {"enabled": False}, "coverage": {"enabled": coverage}},
        "suppress-health-check": ["all"],
    })
    schema = schemathesis.openapi.from_dict(SPEC, config=config)
    schema.app = APP
    return schema


STATS: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)


def print_stats(callers) -> None:
    print(f"\nschemathesis: {len(STATS['operations'])} operations, "
          + "; ".join(f"{who}: {dict(STATS[who])}" for who in callers if who in STATS)
          + f"\nbusiest: {STATS['operations'].most_common(5)}")


def call_and_check(case, caller: str, headers: dict[str, str]) -> None:
    response = case.call(headers=headers)
    STATS[caller]["requests"] += 1
    STATS[caller][f"status {response.status_code}"] += 1
    STATS["operations"][f"{case.operation.method.upper()} {case.operation.path}"] += 1
    try:
        op = (case.operation.method.upper(), case.operation.path)
        checks = [c for c in CHECKS if c is not not_a_server_error] \
            if op in SERVER_ERRORS_DOCUMENTED else CHECKS
        case.validate_response(response, checks=checks, headers=headers)
    except Exception:
        STATS[caller]["failures"] += 1
        raise


class Database:
    """A fresh database for one module: SQLite under ``tmp``, or a PostgreSQL database of
    its own when the tests run on PostgreSQL; settings pointed at it until ``close``."""

    def __init__(self, tmp) -> None:
        from sqlalchemy import create_engine, text

        from service.db.engine import reset_engine
        from service.settings import get_settings
        from tests.conftest import PG_URL, alembic_upgrade

        self.mp = pytest.MonkeyPatch()
        self.mp.setenv("LVMCAL_DATA_DIR", str(tmp))
        self.mp.delenv("LVMCAL_BROKER_URL", raising=False)
        self.pg_name = None
        if PG_URL:
            self.pg_name = f"lvmcal_contract_{uuid.uuid4().hex[:8]}"
            self._admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
            with self._admin.connect() as c:
                c.execute(text(f'CREATE DATABASE "{self.pg_name}"'))
            self.mp.setenv("LVMCAL_DATABASE_URL", PG_URL.rsplit("/", 1)[0] + "/" + self.pg_name)
        else:
            self.mp.delenv("LVMCAL_DATABASE_URL", raising=False)
        get_settings.cache_clear()
        reset_engine()
        alembic_upgrade(get_settings().sqlalchemy_url)

    def close(self) -> None:
        from sqlalchemy import text

        from service.db.engine import reset_engine
        from service.settings import get_settings

        reset_engine()
        get_settings.cache_clear()
        self.mp.undo()
        if self.pg_name:
            with self._admin.connect() as c:
                c.execute(text(f'DROP DATABASE IF EXISTS "{self.pg_name}" WITH (FORCE)'))
            self._admin.dispose()


def seed(headers: dict[str, dict[str, str]]) -> None:
    """The example networks, a succeeded self-calibration (version 1, approved and active)
    and a measurement job, made with the callers' ``headers`` (admin, submitter, reviewer)."""
    from fastapi.testclient import TestClient

    from service.usecases.jobs import execute_job

    with TestClient(APP) as c:
        for ex in NETWORK_EXAMPLES.values():
            r = c.post("/v1/networks", json=ex["value"], headers=headers["admin"])
            assert r.status_code == 201, r.text
        for kind in ("multilateration.selfcal", "multilateration.measure"):
            r = c.post("/v1/sessions", json=UPLOAD_EXAMPLES[kind]["value"],
                       headers=headers["submitter"])
            assert r.status_code == 202, r.text
            assert execute_job(r.json()["job"]["id"], "contract") == "succeeded"
            if kind == "multilateration.selfcal":
                base = "/v1/networks/cell-7/versions/1"
                assert c.post(base + "/approve", headers=headers["reviewer"],
                              json={"meaning": "reviewed"}).status_code == 200
                assert c.post(base + "/activate", headers=headers["reviewer"],
                              json={}).status_code == 200
