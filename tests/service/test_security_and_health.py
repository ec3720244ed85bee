"""Bearer-token mode (production) and readiness when a dependency is down."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from service.settings import get_settings

TOKENS = {"tok-sam": {"name": "sam.submitter", "roles": ["submitter"]},
          "tok-rita": {"name": "rita.reviewer", "roles": ["reviewer"]}}


@pytest.fixture
def secured(env, monkeypatch):
    monkeypatch.setenv("LVMCAL_API_TOKENS", json.dumps(TOKENS))
    get_settings.cache_clear()
    from service.api.app import create_app

    with TestClient(create_app()) as c:
        yield c
    get_settings.cache_clear()


def test_tokens_are_required_and_name_the_actor(secured):
    body = {"id": "cell-s", "name": "S", "kind": "multilateration"}
    r = secured.post("/v1/networks", json=body)
    assert r.status_code == 401 and r.headers["content-type"].startswith("application/problem")
    r = secured.post("/v1/networks", json=body, headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401
    # headers of the open development mode are ignored once tokens are configured
    r = secured.post("/v1/networks", json=body, headers={"X-Actor": "mallory"})
    assert r.status_code == 401
    r = secured.post("/v1/networks", json=body, headers={"Authorization": "Bearer tok-sam"})
    assert r.status_code == 201 and r.json()["created_by"] == "sam.submitter"
    tol = {"max_pdop": 2.0}
    assert secured.put("/v1/networks/cell-s/tolerances", json=tol,
                       headers={"Authorization": "Bearer tok-sam"}).status_code == 403
    assert secured.put("/v1/networks/cell-s/tolerances", json=tol,
                       headers={"Authorization": "Bearer tok-rita"}).status_code == 200


def test_readiness_reports_an_unreachable_broker(env, monkeypatch):
    monkeypatch.setenv("LVMCAL_BROKER_URL", "redis://127.0.0.1:1/0")  # nothing listens there
    get_settings.cache_clear()
    from service.api.app import create_app

    with TestClient(create_app(reconciler=False)) as c:
        r = c.get("/v1/health/ready")
        assert c.get("/v1/health/live").status_code == 200
    get_settings.cache_clear()
    assert r.status_code == 503
    assert r.json()["checks"]["database"] == "ok"
    assert r.json()["checks"]["broker"].startswith("error")
