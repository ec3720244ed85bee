"""/docs and /redoc work on a plant network without internet: their HTML loads nothing from
outside the service, the vendored assets are served (with their licenses kept), and the
pages are public even when the service requires API keys."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient

from service.api.app import STATIC, create_app

ASSETS = ["swagger-ui/swagger-ui-bundle.js", "swagger-ui/swagger-ui.css",
          "swagger-ui/favicon-32x32.png", "redoc/redoc.standalone.js"]


@pytest.fixture
def plain_client(env):
    with TestClient(create_app()) as c:
        yield c


def _urls(html: str) -> list[str]:
    return re.findall(r"""(?:src|href|url)\s*[=:]\s*['"]([^'"]+)['"]""", html)


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_reference_only_the_service(plain_client, page):
    r = plain_client.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert not re.search(r"https?://", r.text), re.findall(r"https?://\S+", r.text)
    urls = _urls(r.text)
    assert "/openapi.json" in urls and any(u.startswith("/static/") for u in urls), urls
    for url in urls:
        assert plain_client.get(url).status_code == 200, url


def test_assets_are_served_with_their_licenses(plain_client):
    for asset in ASSETS:
        r = plain_client.get(f"/static/{asset}")
        assert r.status_code == 200 and len(r.content) > 500, asset
    assert plain_client.get("/static/swagger-ui/swagger-ui.css").headers[
        "content-type"].startswith("text/css")
    for lic in ("swagger-ui/LICENSE", "swagger-ui/NOTICE", "redoc/LICENSE"):
        assert (STATIC / lic).stat().st_size > 0


def test_behind_a_proxy_prefix_the_assets_follow(env):
    with TestClient(create_app(), root_path="/lvmcal") as c:
        html = c.get("/docs").text
    assert "/lvmcal/static/swagger-ui/swagger-ui-bundle.js" in html
    assert "/lvmcal/openapi.json" in html


def test_docs_are_public_when_keys_exist(plain_client):
    from service.db.engine import unit_of_work
    from service.keys import create_key

    with unit_of_work() as db:
        create_key(db, site="default", name="ops", roles=["admin"], created_by="test")
    assert plain_client.get("/v1/networks").status_code == 401  # the API is closed now
    for url in ("/docs", "/redoc", "/openapi.json", "/static/redoc/redoc.standalone.js"):
        assert plain_client.get(url).status_code == 200, url
