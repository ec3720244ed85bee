"""schemathesis over the whole published OpenAPI surface, in-process (ASGI), bounded.

Every operation of the document the service publishes is called with generated requests
(schema examples, the coverage phase's boundary values, then fuzzed positive and negative
inputs; fixed seed, a few dozen per operation) as an admin, as an anonymous caller and as
a caller of each other role (submitter, reviewer, auditor) of open development mode (keys
mode: ``test_openapi_contract_keys.py``), against a database holding the documented
example networks, a succeeded self-calibration with its version and a measurement job.
Checks on every response:

* ``not_a_server_error``: no 5xx;
* ``status_code_conformance``: the status is documented for the operation;
* ``content_type_conformance``: the media type is the documented one (problems:
  ``application/problem+json``);
* ``response_schema_conformance``: the body matches the documented schema.

Runs on SQLite, or on a fresh PostgreSQL database with ``LVMCAL_TEST_DATABASE_URL``.
Findings are counted per run and printed (``-s``); the figures are in the module's last test.
"""

from __future__ import annotations

import pytest

from tests.contract.harness import Database, call_and_check, make_schema, print_stats, seed

ADMIN = {"X-Actor": "schemathesis", "X-Roles": "submitter,reviewer,admin,auditor"}
ANONYMOUS: dict[str, str] = {}  # open mode's default: actor anonymous, role submitter
ROLE_HEADERS = {role: {"X-Actor": f"schemathesis.{role}", "X-Roles": role}
                for role in ("submitter", "reviewer", "auditor")}
CALLERS = ("admin", "anonymous", *ROLE_HEADERS)
MAX_EXAMPLES = 15

#: the admin reaches every handler: all phases (the coverage phase's boundary values are
#: most of the requests); the anonymous caller mostly meets 403s: examples and fuzzing; the
#: single roles: fewer fuzzed examples (what they may do, the admin run covers in depth)
admin_schema = make_schema(coverage=True, max_examples=MAX_EXAMPLES)
anonymous_schema = make_schema(coverage=False, max_examples=MAX_EXAMPLES)
role_schema = make_schema(coverage=False, max_examples=4)


@pytest.fixture(scope="module", autouse=True)
def seeded_database(tmp_path_factory):
    """A fresh database with the example networks, a succeeded self-calibration (version 1,
    approved and active) and a measurement job; open development mode."""
    db = Database(tmp_path_factory.mktemp("contract"))
    # open mode throughout: a key made by a generated POST /v1/keys would close the service
    # (keys are permanent rows), and the rest of the run would meet nothing but 401s
    db.mp.setattr("service.security.keys_exist", lambda _db: False)
    seed({"admin": ADMIN, "submitter": ANONYMOUS, "reviewer": {"X-Actor": "rita",
                                                               "X-Roles": "reviewer"}})
    yield
    print_stats(CALLERS)
    db.close()


@admin_schema.parametrize()
def test_operation_conforms_as_admin(case):
    call_and_check(case, "admin", ADMIN)


@anonymous_schema.parametrize()
def test_operation_conforms_as_anonymous(case):
    call_and_check(case, "anonymous", ANONYMOUS)


@role_schema.parametrize()
@pytest.mark.parametrize("role", list(ROLE_HEADERS))
def test_operation_conforms_as_role(case, role):
    call_and_check(case, role, ROLE_HEADERS[role])
