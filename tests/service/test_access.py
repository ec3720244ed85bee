"""Keys, roles and sites on every route, driven by the published OpenAPI paths.

The policy is stated here independently of the code (:data:`POLICY`): a route that is added
without a row fails :func:`test_every_operation_has_a_rule`, and every row is tried with a
key of every role, with no key, and with a key of another site.
"""

from __future__ import annotations

import re
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import inspect, select, text

from service.db.engine import get_engine, unit_of_work
from service.db.models import ApiKey
from service.keys import create_key, revoke_key
from service.security import route_permissions
from service.usecases.jobs import execute_job
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload

#: operationId -> the permission it needs (None: public). Written from the issue, not
#: read from the code: submitters upload and read, reviewers review (and read and audit),
#: auditors read and audit, admins do everything of their site.
POLICY: dict[str, str | None] = {
    "liveness": None, "readiness": None,
    "create_network": "register", "list_networks": "read", "get_network": "read",
    "put_tolerances": "review",
    "upload_session": "submit", "get_session": "read", "get_session_raw": "read",
    "list_jobs": "read", "get_job": "read", "get_job_result": "read",
    "get_job_report": "read", "get_job_report_as": "read",
    "list_versions": "read", "get_active_version": "read", "diff_versions": "read",
    "get_version": "read", "get_version_covariance": "read", "get_version_record": "read",
    "get_version_report": "read", "get_version_report_as": "read", "get_drift": "read",
    "get_consecutive_drift": "read",
    "approve_version": "review", "reject_version": "review", "activate_version": "review",
    "retire_version": "review",
    "list_audit_events": "audit", "verify_audit_chain": "audit",
    "list_api_keys": "admin", "create_api_key": "admin", "revoke_api_key": "admin",
    # exports (results out)
    "get_job_points_csv": "read", "get_job_points_qif": "read",
    "get_version_stations_csv": "read",
    # webhooks
    "create_webhook": "admin", "list_webhooks": "admin", "get_webhook": "admin",
    "delete_webhook": "admin", "list_webhook_deliveries": "admin",
    "redeliver_webhook_delivery": "admin", "get_webhook_delivery": "admin",
}
HOLDS = {"submitter": {"read", "submit", "register"},
         "reviewer": {"read", "review", "register", "audit"},
         "auditor": {"read", "audit"},
         "admin": {"read", "submit", "register", "review", "audit", "admin"}}
METHODS = ("get", "post", "put", "patch", "delete")


def _operations(client) -> list[tuple[str, str, str]]:
    spec = client.get("/openapi.json").json()
    return [(op["operationId"], method, path) for path, item in spec["paths"].items()
            for method, op in item.items() if method in METHODS]


@pytest.fixture
def keyed(env):
    """Keys of every role at site plant-a and an all-role key at plant-b; a client."""
    keys = {}
    with unit_of_work() as db:
        for role in HOLDS:
            keys[role] = create_key(db, site="plant-a", name=f"{role} A", roles=[role],
                                    created_by="test")[1]
        keys["other_site"] = create_key(db, site="plant-b", name="Bea", roles=list(HOLDS),
                                        created_by="test")[1]
        keys["alice"] = create_key(db, site="plant-a", name="  Alice ", roles=["submitter"],
                                   created_by="test")[1]
        keys["alice_reviewer"] = create_key(db, site="plant-a", name="ALICE",
                                            roles=["reviewer"], created_by="test")[1]
    from service.api.app import create_app

    with TestClient(create_app()) as c:
        yield c, keys


def _auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _fill(path: str, ids: dict[str, str]) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: ids.get(m.group(1), "x" * 8), path)


def _call(client, method: str, path: str, headers: dict):
    if method in ("post", "put", "patch"):
        return client.request(method.upper(), path, json={}, headers=headers)
    return client.request(method.upper(), path, headers=headers)


def test_every_operation_has_a_rule(client):
    ops = {op for op, _m, _p in _operations(client)}
    assert ops - POLICY.keys() == set(), "routes without an access rule in POLICY"
    declared = route_permissions(client.app)
    for op in ops:
        want = POLICY[op]
        got = declared[op]
        if want is None:
            assert got == set(), (op, got)
        else:  # the route's strictest permission is the policy's (plus read for scoping)
            assert want in got and got <= {want, "read"}, (op, want, got)


def test_each_role_is_allowed_and_refused_per_policy(keyed):
    client, keys = keyed
    client.post("/v1/networks", json={"id": "cell-a", "name": "A", "kind": "multilateration"},
                headers=_auth(keys["admin"]))
    ids = {"network_id": "cell-a", "number": "1", "fmt": "json"}
    tried = 0
    for op, method, path in _operations(client):
        url = _fill(path, ids)
        r = _call(client, method, url, {})
        if POLICY[op] is None:
            assert r.status_code not in (401, 403), (op, r.status_code)
            continue
        assert r.status_code == 401, (op, r.status_code, r.text)
        assert r.headers["content-type"].startswith("application/problem+json")
        assert r.headers["www-authenticate"].startswith("Bearer"), op
        assert r.json()["type"].endswith("/unauthorized")
        for role, key in keys.items():
            if role not in HOLDS:
                continue
            r = _call(client, method, url, _auth(key))
            allowed = POLICY[op] in HOLDS[role]
            if allowed:
                assert r.status_code not in (401, 403), (op, role, r.status_code, r.text)
            else:
                assert r.status_code == 403, (op, role, r.status_code, r.text)
                assert r.json()["type"].endswith("/missing_role"), (op, role)
            tried += 1
    assert tried >= 4 * 30


def _selfcal_job(client, key: str, network: str) -> dict:
    rng = np.random.default_rng(3)
    stations, home, targets = selfcal_truth(rng)
    lengths = relative_lengths(stations, home, targets, 0.001, rng)
    r = client.post("/v1/sessions", json=selfcal_upload(network, lengths, 0.001,
                                                         nominal=stations),
                    headers=_auth(key))
    assert r.status_code == 202, r.text
    job = r.json()["job"]
    assert execute_job(job["id"], "test-worker") == "succeeded"
    return client.get(f"/v1/jobs/{job['id']}", headers=_auth(key)).json()


def test_a_site_sees_nothing_of_another_site(keyed):
    client, keys = keyed
    a = _auth(keys["admin"])
    assert client.post("/v1/networks", json={"id": "cell-a", "name": "A",
                                             "kind": "multilateration"}, headers=a
                       ).status_code == 201
    job = _selfcal_job(client, keys["admin"], "cell-a")
    assert job["created_version"]["number"] == 1
    key_id = keys["alice"].split("_")[1]  # (the loop below revokes it, as A may)
    ids = {"network_id": "cell-a", "number": "1", "fmt": "json", "job_id": job["id"],
           "session_id": job["session_id"], "key_id": key_id}
    b = _auth(keys["other_site"])
    hidden = 0
    for op, method, path in _operations(client):
        if POLICY[op] is None:
            continue
        url = _fill(path, ids)
        mine = _call(client, method, url, a)
        theirs = _call(client, method, url, b)
        if "{" in path:  # names an object of site A: as if it did not exist
            assert theirs.status_code == 404, (op, theirs.status_code, theirs.text)
            assert "cell-a" not in theirs.text or "not found" in theirs.text, op
            hidden += 1
        elif method == "get":  # a list: none of A's objects
            assert theirs.status_code == 200, (op, theirs.status_code, theirs.text)
            assert mine.status_code == 200, (op, mine.status_code)
            for secret in ("cell-a", job["id"], job["session_id"], key_id):
                assert secret not in theirs.text, (op, secret)
    assert hidden >= 20
    # an upload naming A's network from B is refused like an unknown network
    r = client.post("/v1/sessions", json={**selfcal_upload("cell-a", np.zeros((10, 4)), 0.001)},
                    headers=b)
    assert r.status_code == 422 and r.json()["errors"][0]["reason"] == "unknown_network"
    # B's own network of the same id cannot be made (ids are global) but reveals no owner
    r = client.post("/v1/networks", json={"id": "cell-a", "name": "B",
                                          "kind": "multilateration"}, headers=b)
    assert r.status_code == 409 and "plant-a" not in r.text
    events = client.get("/v1/audit/events", params={"limit": 1000}, headers=b).json()
    assert [e for e in events["items"] if e["network_id"] == "cell-a"] == []
    r = client.get("/v1/audit/events", params={"network_id": "cell-a"}, headers=a)
    assert r.status_code == 200 and r.json()["items"], r.text


def test_keys_are_hashed_at_rest_revocable_and_expire(keyed):
    client, keys = keyed
    key = keys["submitter"]
    assert client.get("/v1/networks", headers=_auth(key)).status_code == 200
    # the database holds no key nor its secret part, only the SHA-256
    secret = key.split("_", 2)[2]
    with get_engine().connect() as conn:
        for table in inspect(conn).get_table_names():
            for row in conn.execute(text(f'SELECT * FROM "{table}"')):
                blob = " ".join(map(str, row))
                assert key not in blob and secret not in blob, table
    # revocation works at once; an expired key is refused with its own reason
    key_id = key.split("_")[1]
    with unit_of_work() as db:
        revoke_key(db, key_id, by="admin")
        expiring = create_key(db, site="plant-a", name="temp", roles=["submitter"],
                              created_by="test",
                              expires_at=datetime.now(UTC) + timedelta(seconds=1))
        db.flush()
        db.get(ApiKey, expiring[0].id).expires_at = datetime.now(UTC) - timedelta(seconds=1)
    r = client.get("/v1/networks", headers=_auth(key))
    assert r.status_code == 401 and "revoked" in r.json()["detail"]
    r = client.get("/v1/networks", headers=_auth(expiring[1]))
    assert r.status_code == 401 and "expired" in r.json()["detail"]
    tampered = key[:-4] + ("AAAA" if not key.endswith("AAAA") else "BBBB")
    assert client.get("/v1/networks", headers=_auth(tampered)).status_code == 401
    # X-API-Key works as well; open-mode headers are ignored once keys exist
    assert client.get("/v1/networks", headers={"X-API-Key": keys["auditor"]}).status_code == 200
    r = client.get("/v1/networks", headers={"X-Actor": "mallory", "X-Roles": "admin"})
    assert r.status_code == 401
    # the admin routes: list (no key material), create (shown once), revoke
    admin = _auth(keys["admin"])
    listed = client.get("/v1/keys", headers=admin).json()["items"]
    assert {k["site"] for k in listed} == {"plant-a"} and all("key" not in k for k in listed)
    r = client.post("/v1/keys", json={"name": "mes-cell-7", "roles": ["submitter"]},
                    headers=admin)
    assert r.status_code == 201 and r.json()["key"].startswith("lvmcal_")
    assert r.headers["cache-control"] == "no-store"
    new = r.json()
    assert client.get("/v1/networks", headers=_auth(new["key"])).status_code == 200
    assert client.post(f"/v1/keys/{new['id']}/revoke", headers=admin).status_code == 200
    assert client.get("/v1/networks", headers=_auth(new["key"])).status_code == 401
    with unit_of_work() as db:  # key events are in the audit chain, of the key's site
        actions = [a for (a,) in db.execute(select(text("action")).select_from(
            text("audit_events")).where(text("subject_type = 'api_key'")))]
    assert actions.count("key.created") >= 7 and "key.revoked" in actions


def test_four_eyes_compares_normalised_names_and_tolerances_need_a_reviewer(keyed):
    client, keys = keyed
    sub = _auth(keys["alice"])
    r = client.post("/v1/networks", json={"id": "cell-t", "name": "T", "kind": "multilateration",
                                          "tolerances": {"max_parameter_sigma": 1e300}},
                    headers=sub)
    assert r.status_code == 403 and r.json()["type"].endswith("/missing_role")
    r = client.post("/v1/networks", json={"id": "cell-t", "name": "T",
                                          "kind": "multilateration"}, headers=sub)
    assert r.status_code == 201 and r.json()["created_by"] == "alice"
    job = _selfcal_job(client, keys["alice"], "cell-t")
    assert job["created_by"] == "alice"
    # "ALICE" (a reviewer key of the same person) may not approve what "  Alice " made
    r = client.post("/v1/networks/cell-t/versions/1/approve",
                    json={"meaning": "reviewed residuals and uncertainties"},
                    headers=_auth(keys["alice_reviewer"]))
    assert r.status_code == 403 and "cannot approve" in r.json()["detail"], r.text
    r = client.post("/v1/networks/cell-t/versions/1/approve",
                    json={"meaning": "reviewed residuals and uncertainties",
                          "override": {"reason": "test network, sigma budget not set yet"}},
                    headers=_auth(keys["reviewer"]))
    assert r.status_code in (200, 422), r.text  # 422: it passed, no override needed
