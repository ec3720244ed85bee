"""The published OpenAPI document says what the service does around its routes: every error
a problem document, the problems each operation can answer, who may call it, and tags with
descriptions; also for routers the post-processing has never seen."""

from __future__ import annotations

import pytest
from fastapi import APIRouter, Depends, Header

from service.api.app import create_app
from service.api.openapi import SECURED, api_routes
from service.api.problems import PROBLEM
from service.security import Actor, requires

PUBLIC = {"liveness", "readiness"}
METHODS = {"get", "put", "post", "delete", "patch"}


def _operations(spec: dict):
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            if method in METHODS:
                yield path, method, op


@pytest.fixture(scope="module")
def spec() -> dict:
    return create_app().openapi()


def test_fastapi_validation_error_models_are_gone(spec):
    text = str(spec)
    assert "HTTPValidationError" not in text and "#/components/schemas/ValidationError" not in text
    assert spec["components"]["schemas"]["Problem"]["required"] == ["title", "status"]


def test_every_error_is_a_problem_document(spec):
    plain = []
    for path, method, op in _operations(spec):
        for code, resp in op["responses"].items():
            if int(code) < 400:
                continue
            assert resp["description"] and resp["description"] != "Validation Error"
            if op["operationId"] == "readiness" and code == "503":
                plain.append(code)  # the readiness body (checks), documented as such
                continue
            assert resp["content"] == {PROBLEM: {"schema": {
                "$ref": "#/components/schemas/Problem"}}}, (method, path, code)
    assert plain == ["503"]


def test_who_may_call_each_operation_is_documented(spec):
    schemes = spec["components"]["securitySchemes"]
    assert schemes["bearerAuth"]["scheme"] == "bearer"
    assert schemes["apiKeyHeader"] == {**schemes["apiKeyHeader"], "in": "header",
                                      "name": "X-API-Key"}
    for path, method, op in _operations(spec):
        codes = set(op["responses"])
        if op["operationId"] in PUBLIC:
            assert op["security"] == [] and not {"401", "403"} & codes
            assert "**Public:**" in op["description"]
            continue
        assert op["security"] == SECURED, (method, path)
        assert {"401", "403", "422"} <= codes, (method, path)
        assert "WWW-Authenticate" in op["responses"]["401"]["headers"]
        assert "**Permission:** `" in op["description"], (method, path)
        if "{" in path:
            assert "404" in codes, (method, path)
        if "requestBody" in op:
            assert {"400", "413"} <= codes, (method, path)


def test_permissions_in_the_descriptions_name_the_roles(spec):
    ops = {op["operationId"]: op for _, _, op in _operations(spec)}
    assert ops["approve_version"]["description"].endswith(
        "**Permission:** `review` (roles: admin, reviewer).")  # not the router's `read`
    assert ops["upload_session"]["description"].endswith(
        "**Permission:** `submit` (roles: admin, submitter).")


def test_retry_after_and_location_headers(spec):
    upload = spec["paths"]["/v1/sessions"]["post"]["responses"]
    assert "Location" in upload["202"]["headers"] and "Location" in upload["200"]["headers"]
    assert {"413", "415"} <= set(upload)
    report = spec["paths"]["/v1/jobs/{job_id}/report"]["get"]["responses"]
    assert "Retry-After" in report["409"]["headers"]
    assert "Retry-After" in report["503"]["headers"]


def test_raw_downloads_document_their_media_types(spec):
    raw = spec["paths"]["/v1/sessions/{session_id}/raw"]["get"]["responses"]["200"]
    assert {"application/json", "multipart/form-data"} <= set(raw["content"])
    cov = spec["paths"]["/v1/networks/{network_id}/versions/{number}/covariance"]["get"]
    assert "application/octet-stream" in cov["responses"]["200"]["content"]


def test_every_tag_is_described(spec):
    used = {t for _, _, op in _operations(spec) for t in op.get("tags", [])}
    described = {t["name"]: t["description"] for t in spec["tags"]}
    assert used == set(described)
    assert all(len(d) > 20 for d in described.values()), described


def test_every_route_is_in_the_document(spec):
    app = create_app()
    documented = {(p, m) for p, m, _ in _operations(spec)}
    routes = {(r.path_format, m.lower()) for r in api_routes(app) for m in r.methods}
    assert routes == documented


def test_a_router_it_has_never_seen_is_covered():
    """A new router needs nothing in the post-processing: permissions, path parameters,
    bodies and headers are found on the route itself."""
    router = APIRouter(prefix="/gadgets", tags=["gadgets"])

    @router.post("/{gadget_id}/polish", summary="Polish a gadget")
    def polish_gadget(gadget_id: str, body: dict, if_match: str | None = Header(None),
                      actor: Actor = Depends(requires("review"))) -> dict:
        return {}

    @router.get("/count", summary="Count gadgets")
    def count_gadgets() -> dict:
        return {}

    app = create_app()
    app.include_router(router, prefix="/v1")
    spec = app.openapi()
    polish = spec["paths"]["/v1/gadgets/{gadget_id}/polish"]["post"]
    assert {"400", "401", "403", "404", "413", "422"} <= set(polish["responses"])
    assert polish["security"] == SECURED
    assert polish["description"].endswith("**Permission:** `review` (roles: admin, reviewer).")
    assert polish["responses"]["422"]["content"][PROBLEM]
    count = spec["paths"]["/v1/gadgets/count"]["get"]
    assert count["security"] == [] and set(count["responses"]) == {"200"}
    # an undescribed tag gets its router module's docstring (here: this module's)
    tags = {t["name"]: t["description"] for t in spec["tags"]}
    assert tags["gadgets"].startswith("The published OpenAPI document says what")
