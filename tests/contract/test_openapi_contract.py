"""schemathesis over the whole published OpenAPI surface, in-process (ASGI), bounded.

Every operation of the document the service publishes is called with generated requests
(schema examples, the coverage phase's boundary values, then fuzzed positive and negative
inputs; fixed seed, a few dozen per operation) as an admin and as an anonymous caller of
open development mode, against a database holding the documented example networks, a
succeeded self-calibration with its version and a measurement job. Checks on every response:

* ``not_a_server_error``: no 5xx;
* ``status_code_conformance``: the status is documented for the operation;
* ``content_type_conformance``: the media type is the documented one (problems:
  ``application/problem+json``);
* ``response_schema_conformance``: the body matches the documented schema.

Findings are counted per run and printed (``-s``); the figures are in the module's last test.
"""

from __future__ import annotations

import collections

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
MAX_EXAMPLES = 15

ADMIN = {"X-Actor": "schemathesis", "X-Roles": "submitter,reviewer,admin,auditor"}
ANONYMOUS: dict[str, str] = {}  # open mode's default: actor anonymous, role submitter
CALLERS = ("admin", "anonymous")


def _config(coverage: bool) -> SchemathesisConfig:
    return SchemathesisConfig.from_dict({
        "seed": SEED,
        "generation": {"max-examples": MAX_EXAMPLES, "deterministic": True,
                       "database": "none", "with-security-parameters": False,
                       "no-shrink": True},
        "phases": {"stateful": {"enabled": False}, "coverage": {"enabled": coverage}},
        "suppress-health-check": ["all"],
    })


APP = create_app()
SPEC = APP.openapi()
#: the admin reaches every handler: all phases (the coverage phase's boundary values are
#: most of the requests); the anonymous caller mostly meets 403s: examples and fuzzing
admin_schema = schemathesis.openapi.from_dict(SPEC, config=_config(coverage=True))
anonymous_schema = schemathesis.openapi.from_dict(SPEC, config=_config(coverage=False))
admin_schema.app = anonymous_schema.app = APP
STATS: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)


@pytest.fixture(scope="module", autouse=True)
def seeded_database(tmp_path_factory):
    """A fresh SQLite database with the example networks, a succeeded self-calibration
    (version 1, approved and active) and a measurement job; open development mode."""
    from fastapi.testclient import TestClient

    from service.db.engine import reset_engine
    from service.settings import get_settings
    from service.usecases.jobs import execute_job
    from tests.conftest import alembic_upgrade

    mp = pytest.MonkeyPatch()
    mp.setenv("LVMCAL_DATA_DIR", str(tmp_path_factory.mktemp("contract")))
    mp.delenv("LVMCAL_DATABASE_URL", raising=False)
    mp.delenv("LVMCAL_BROKER_URL", raising=False)
    get_settings.cache_clear()
    reset_engine()
    alembic_upgrade(get_settings().sqlalchemy_url)
    # open mode throughout: a key made by a generated POST /v1/keys would close the service
    # (keys are permanent rows), and the rest of the run would meet nothing but 401s
    mp.setattr("service.security.keys_exist", lambda _db: False)
    reviewer = {"X-Actor": "rita", "X-Roles": "reviewer"}
    with TestClient(APP) as c:
        for ex in NETWORK_EXAMPLES.values():
            assert c.post("/v1/networks", json=ex["value"]).status_code == 201
        for kind in ("multilateration.selfcal", "multilateration.measure"):
            r = c.post("/v1/sessions", json=UPLOAD_EXAMPLES[kind]["value"])
            assert r.status_code == 202, r.text
            assert execute_job(r.json()["job"]["id"], "contract") == "succeeded"
            if kind == "multilateration.selfcal":
                base = "/v1/networks/cell-7/versions/1"
                assert c.post(base + "/approve", headers=reviewer,
                              json={"meaning": "reviewed"}).status_code == 200
                assert c.post(base + "/activate", headers=reviewer, json={}).status_code == 200
    yield
    print(f"\nschemathesis: {len(STATS['operations'])} operations, "
          + "; ".join(f"{who}: {dict(STATS[who])}" for who in CALLERS)
          + f"\nbusiest: {STATS['operations'].most_common(5)}")
    reset_engine()
    get_settings.cache_clear()
    mp.undo()


def _call_and_check(case, caller: str, headers: dict[str, str]) -> None:
    response = case.call(headers=headers)
    STATS[caller]["requests"] += 1
    STATS[caller][f"status {response.status_code}"] += 1
    STATS["operations"][f"{case.operation.method.upper()} {case.operation.path}"] += 1
    try:
        case.validate_response(response, checks=CHECKS, headers=headers)
    except Exception:
        STATS[caller]["failures"] += 1
        raise


@admin_schema.parametrize()
def test_operation_conforms_as_admin(case):
    _call_and_check(case, "admin", ADMIN)


@anonymous_schema.parametrize()
def test_operation_conforms_as_anonymous(case):
    _call_and_check(case, "anonymous", ANONYMOUS)
