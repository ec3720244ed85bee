"""Readiness when a dependency is down (keys, roles and sites: tests/service/test_access.py)."""

from __future__ import annotations

from fastapi.testclient import TestClient

from service.settings import get_settings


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
