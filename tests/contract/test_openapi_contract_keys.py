"""schemathesis over the published OpenAPI surface with real API keys (keys mode).

A fresh database (SQLite, or PostgreSQL with ``LVMCAL_TEST_DATABASE_URL``) holds one key per
role (submitter, reviewer, auditor, admin) of site ``plant-1``, the example networks of that
site, a succeeded self-calibration (version 1, approved and active) and a measurement job,
all made through the API with those keys. Every operation is then called with generated
requests (examples and fuzzing, fixed seed, bounded) with each key as ``Authorization:
Bearer`` and with no key at all (401 wherever a key is needed). Checks as in
``test_openapi_contract.py``: no 5xx, documented status, documented media type, documented
body.

A generated ``POST /v1/keys/{key_id}/revoke`` could revoke the key the run is using: such a
case is sent with another key id (one made for the purpose), so the callers' keys stay valid
for the whole run; keys a generated ``POST /v1/keys`` makes are harmless extras.
"""

from __future__ import annotations

import pytest

from tests.contract.harness import (
    ROLES,
    Database,
    call_and_check,
    make_schema,
    print_stats,
    seed,
)

SITE = "plant-1"
KEYS: dict[str, str] = {}  # role -> key (made by the module fixture)
PROTECTED: set[str] = set()  # the callers' key ids
SPARE: dict[str, str] = {}
CALLERS = (*ROLES, "no key")

schema = make_schema(coverage=False, max_examples=4)


def _headers(role: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {KEYS[role]}"} if role in KEYS else {}


@pytest.fixture(scope="module", autouse=True)
def keyed_database(tmp_path_factory):
    from service.db.engine import unit_of_work
    from service.keys import create_key

    db = Database(tmp_path_factory.mktemp("contract-keys"))
    with unit_of_work() as s:
        for role in ROLES:
            row, key = create_key(s, site=SITE, name=f"schemathesis {role}", roles=[role],
                                  created_by="contract")
            KEYS[role] = key
            PROTECTED.add(row.id)
        row, _ = create_key(s, site=SITE, name="spare", roles=["auditor"], created_by="contract")
        SPARE["id"] = row.id
    seed({role: _headers(role) for role in ("admin", "submitter", "reviewer")})
    yield
    print_stats([f"key:{role}" for role in CALLERS])
    db.close()
    KEYS.clear()
    PROTECTED.clear()


def _spare_the_callers(case) -> None:
    params = case.path_parameters or {}
    if case.operation.path.endswith("/revoke") and params.get("key_id") in PROTECTED:
        params["key_id"] = SPARE["id"]


@schema.parametrize()
@pytest.mark.parametrize("role", CALLERS)
def test_operation_conforms_with_key(case, role):
    _spare_the_callers(case)
    call_and_check(case, f"key:{role}", _headers(role))
