"""The published OpenAPI document: FastAPI's, completed with what the routes leave implicit.

FastAPI documents what a route declares; the contract also needs what the app does around
the routes. :func:`complete` walks every route (including routes it has never seen: new
routers need nothing here) and adds, with ``application/problem+json`` and the ``Problem``
schema (RFC 9457):

* **401** (no, unknown, revoked or expired API key; ``WWW-Authenticate``) and **403** (the
  key lacks the operation's permission) to every operation with a :func:`service.security.
  requires` dependency (found by walking the route's dependencies for a ``permission``), its
  security requirement (bearer key or ``X-API-Key``) and the permission in its description;
  operations without one are public (``security: []``);
* **404** to operations with path parameters, **422** to operations with any parameter or
  body (headers of dependencies included), **400** (unparsable) and **413** (too large) to
  operations with a request body;
* the problem media type on every 4xx / 5xx a route declares (its description is kept),
  ``Retry-After`` on 409 / 429 / 503 and ``Location`` on 201 / 202;

removes FastAPI's ``HTTPValidationError`` (the 422 bodies are problems), publishes the upload
union under the stable name ``SessionUpload`` with an example per session kind
(:mod:`service.api.examples`), describes every tag, and applies the few per-operation facts
no signature shows (:data:`OPERATION_PATCHES`: media types of raw downloads, the
idempotent-replay 200 of an upload, readiness' 503 body).
"""

from __future__ import annotations

import copy
import inspect
import sys
from collections.abc import Iterator
from typing import Any

from fastapi import FastAPI
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from pydantic import TypeAdapter

from schemas.problems import FieldProblem, Problem
from schemas.sessions import SessionUpload
from service.api import examples
from service.api.problems import PROBLEM

REF = "#/components/schemas/{model}"
PROBLEM_REF = {"$ref": "#/components/schemas/Problem"}

#: the security requirement of an operation that needs a key (either way of sending it)
SECURITY_SCHEMES = {
    "bearerAuth": {"type": "http", "scheme": "bearer", "bearerFormat": "lvmcal_<id>_<secret>",
                   "description": "An API key (`lvmcal keys create`, or POST /v1/keys by a "
                                  "site admin), sent as `Authorization: Bearer <key>`."},
    "apiKeyHeader": {"type": "apiKey", "in": "header", "name": "X-API-Key",
                     "description": "The same API key in an `X-API-Key` header."},
}
SECURED = [{"bearerAuth": []}, {"apiKeyHeader": []}]

#: the meaning of each error status where a route says nothing more specific
GENERIC_ERRORS = {
    400: "The body could not be parsed (not JSON, or not UTF-8)",
    401: "No API key, or an unknown, revoked or expired one (reason `unauthorized`); the "
         "`WWW-Authenticate` header names the Bearer scheme",
    403: "The key's roles do not include the permission this operation needs (reason "
         "`missing_role`)",
    404: "Not found: an unknown id, or an object of another site (reason `not_found`)",
    406: "None of the accepted media types is available",
    409: "Conflict with the current state",
    412: "If-Match does not match the current state",
    413: "The request body exceeds the service's limit (reason `too_large`)",
    415: "Unsupported Content-Type",
    422: "Invalid request: `errors[]` name each field and the reason",
    429: "Too many requests; `Retry-After` says when to try again",
    503: "Temporarily unavailable; `Retry-After` says when to try again",
}
_FASTAPI_DEFAULTS = {"Validation Error", "Successful Response"}

HEADERS = {
    "WWW-Authenticate": {"description": "`Bearer realm=\"lvmcal\"`: send an API key",
                         "schema": {"type": "string"}},
    "Retry-After": {"description": "Seconds to wait before asking again",
                    "schema": {"type": "string"}},
    "Location": {"description": "Where the created resource (for an upload: its job) is",
                 "schema": {"type": "string"}},
}
_HEADERS_BY_STATUS = {"401": ["WWW-Authenticate"], "409": ["Retry-After"],
                      "429": ["Retry-After"], "503": ["Retry-After"], "201": ["Location"],
                      "202": ["Location"]}

TAGS = {
    "health": "Liveness and readiness probes for the orchestrator. Public: no API key.",
    "networks": "Measurement networks: a cell's laser-tracker stations or a hall's wMPS "
                "transmitters, with the QA tolerances their reports are judged by.",
    "sessions and jobs": "Upload a measurement session (answered 202 with its job's "
                         "Location, JSON or multipart with CSV tables), poll the job, read "
                         "its result.",
    "calibration versions": "Immutable, numbered calibration versions with their full "
                            "covariance; life cycle candidate -> approved -> active -> "
                            "superseded / retired (a reviewer other than the submitter), "
                            "diff and drift between versions.",
    "reports": "QA reports of jobs and versions: the verdict and its checks as JSON, HTML or "
               "PDF (content negotiation or an explicit .json / .html / .pdf).",
    "audit": "The hash-chained audit log and its verification.",
    "keys": "API keys of a site (admin): create (the key is shown once), list, revoke.",
    "webhooks": "Webhook subscriptions: signed notifications of job and version events.",
    "exports": "Exports of calibration data for other systems.",
}

_READINESS = {"type": "object", "required": ["status", "checks"], "properties": {
    "status": {"type": "string", "enum": ["ready", "not ready"]},
    "checks": {"type": "object", "additionalProperties": {"type": "string"},
               "description": "database, broker: ok, embedded (database queue), or error: "
                              "<exception class>"}}}
_ACCEPTED = {"$ref": "#/components/schemas/SessionAccepted"}

#: per-operation facts the route signatures do not show (filled in where the route's own
#: ``responses`` say nothing)
OPERATION_PATCHES: dict[str, dict[str, Any]] = {
    "liveness": {"responses": {"200": {"description": "The process answers", "content": {
        "application/json": {"schema": {"type": "object", "required": ["status"],
                                        "properties": {"status": {"const": "ok"}}}}}}}},
    "readiness": {"responses": {
        "200": {"description": "Database (and broker) reachable",
                "content": {"application/json": {"schema": _READINESS}}},
        "503": {"description": "Database or broker unreachable (the checks say which); "
                               "this body is not a problem document",
                "content": {"application/json": {"schema": _READINESS}}}}},
    "create_network": {"responses": {
        "409": {"description": "The network id is taken (reason `exists`)"}}},
    "upload_session": {"responses": {
        "202": {"description": "Accepted: the session is stored and its job queued; "
                               "`Location` is the job"},
        "200": {"description": "The same body was uploaded before with this Idempotency-Key: "
                               "the original session and job (nothing new is queued)",
                "content": {"application/json": {"schema": _ACCEPTED}},
                "headers": {"Location": HEADERS["Location"]}},
        "409": {"description": "These bytes were uploaded before for this network (reason "
                               "`duplicate_session`; the problem names the session and job)"},
        "413": {"description": GENERIC_ERRORS[413]},
        "415": {"description": "Neither application/json nor multipart/form-data (reason "
                               "`unsupported`)"},
        "422": {"description": "Invalid session: `errors[]` name the field (e.g. "
                               "`data.lengths[3][1]`, or `lengths.csv: row 7, column B3`) "
                               "and the reason (`finite_number`, `shape`, `too_few_targets`, "
                               "`unknown_network`, `wrong_network_kind`, ...); nothing is "
                               "stored"}}},
    "get_job": {"responses": {"200": {"headers": {"Retry-After": {
        "description": "While the job is queued or running: seconds before asking again",
        "schema": {"type": "string"}}}}}},
    "get_session_raw": {"responses": {"200": {
        "description": "The upload byte for byte, with the Content-Type it was sent with "
                       "(multipart bodies keep their boundary); `Digest` and `ETag` carry "
                       "its SHA-256",
        "content": {"application/json": {"schema": {}},
                    "multipart/form-data": {"schema": {"type": "string",
                                                       "format": "binary"}}}}}},
    "get_version_covariance": {"responses": {"200": {"content": {
        "application/octet-stream": {"schema": {"type": "string", "format": "binary"},
                                     "description": "Row-major '<f8' bytes (Accept: "
                                                    "application/octet-stream)"}}}}},
}


def api_routes(app: FastAPI) -> list[Any]:
    """Every documented API route of ``app`` (included routers flattened: FastAPI >= 0.16x
    keeps them as ``_IncludedRouter`` entries of ``app.routes``, whose effective routes carry
    the full path and dependencies)."""
    try:
        from fastapi.routing import iter_route_contexts
    except ImportError:  # older FastAPI: app.routes is flat
        return [r for r in app.routes if isinstance(r, APIRoute) and r.include_in_schema]
    return [ctx for ctx in iter_route_contexts(app.routes)
            if isinstance(ctx.original_route, APIRoute) and ctx.include_in_schema]


def _dependants(dep: Dependant) -> Iterator[Dependant]:
    yield dep
    for sub in dep.dependencies:
        yield from _dependants(sub)


def route_permissions(route: Any) -> set[str]:
    """The permissions of a route's ``requires(...)`` dependencies, its router's included
    (empty: the route does not ask for one)."""
    return {dep.call.permission for dep in _dependants(route.dependant)
            if getattr(dep.call, "permission", None)}


def _authenticated(route: Any) -> bool:
    """A route that resolves the caller (``requires(...)``, or ``current_actor`` alone)."""
    from service.security import current_actor

    return bool(route_permissions(route)) or any(
        dep.call is current_actor for dep in _dependants(route.dependant))


def _has_inputs(route: Any) -> bool:
    return any(d.path_params or d.query_params or d.header_params or d.cookie_params
               or d.body_params for d in _dependants(route.dependant))


def _fill(into: dict, patch: dict) -> None:
    """Put ``patch`` into ``into`` where the route says nothing (or only FastAPI's defaults:
    an empty schema, 'Successful Response'): what a route declares wins."""
    for key, value in patch.items():
        have = into.get(key)
        if isinstance(value, dict) and isinstance(have, dict) and have:
            _fill(have, value)
        elif have is None or have == {} or have in _FASTAPI_DEFAULTS:
            into[key] = copy.deepcopy(value)


def _problem_response(description: str) -> dict:
    return {"description": description, "content": {PROBLEM: {"schema": PROBLEM_REF}}}


def _permission_text(permissions: set[str]) -> str:
    """The permissions that matter (``read`` besides ``review`` says nothing) and the roles
    holding all of them."""
    from service.security import PERMISSIONS

    if not permissions:
        return "**Authentication:** an API key (any role)."
    roles = frozenset.intersection(*(PERMISSIONS[p] for p in permissions))
    strictest = sorted(p for p in permissions
                       if not any(PERMISSIONS[q] < PERMISSIONS[p] for q in permissions))
    names = " and ".join(f"`{p}`" for p in strictest)
    return f"**Permission:** {names} (roles: {', '.join(sorted(roles)) or 'none'})."


def _complete_operation(op: dict, route: Any) -> None:
    responses: dict[str, dict] = op.setdefault("responses", {})
    _fill(op, OPERATION_PATCHES.get(op.get("operationId", ""), {}))
    wanted: set[int] = set()
    if _authenticated(route):
        wanted |= {401, 403}
        op["security"] = copy.deepcopy(SECURED)
        op["description"] = "\n\n".join(filter(None, [op.get("description"),
                                                      _permission_text(
                                                          route_permissions(route))]))
    else:
        op["security"] = []
        op["description"] = "\n\n".join(filter(None, [op.get("description"),
                                                      "**Public:** no API key needed."]))
    if route.dependant.path_params or "{" in route.path_format:
        wanted.add(404)
    if _has_inputs(route) or "requestBody" in op:
        wanted.add(422)
    if "requestBody" in op:
        wanted |= {400, 413}
    for status in wanted:
        responses.setdefault(str(status), {"description": GENERIC_ERRORS[status]})
    for code, resp in responses.items():
        status = int(code) if code.isdigit() else 0
        if status >= 400 and not _is_plain_json(op, code):
            desc = resp.get("description")
            if not desc or desc in _FASTAPI_DEFAULTS:
                desc = GENERIC_ERRORS.get(status, "Error (RFC 9457 problem)")
            headers = resp.get("headers", {})
            resp.clear()
            resp.update(_problem_response(desc), headers=headers)
        for name in _HEADERS_BY_STATUS.get(code, ()):
            resp.setdefault("headers", {})[name] = HEADERS[name]
        if not resp.get("headers"):
            resp.pop("headers", None)
    op["responses"] = dict(sorted(responses.items()))


def _is_plain_json(op: dict, code: str) -> bool:
    """An error response a patch documents as a non-problem body (readiness' 503)."""
    patched = OPERATION_PATCHES.get(op.get("operationId", ""), {}).get("responses", {})
    return "application/json" in patched.get(code, {}).get("content", {})


def _tag_description(tag: str, routes: list[Any]) -> str:
    if tag in TAGS:
        return TAGS[tag]
    for route in routes:  # a router nobody described here: its module's docstring
        if tag in (route.tags or []):
            doc = inspect.getdoc(sys.modules.get(route.endpoint.__module__))
            if doc:
                return doc.split("\n\n")[0].replace("\n", " ")
    return tag.capitalize()


def _components(spec: dict) -> None:
    comps = spec.setdefault("components", {})
    schemas = comps.setdefault("schemas", {})
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    upload = TypeAdapter(SessionUpload).json_schema(ref_template=REF)
    schemas.update(upload.pop("$defs", {}))
    schemas["SessionUpload"] = upload
    problem = TypeAdapter(Problem).json_schema(ref_template=REF)
    schemas.update(problem.pop("$defs", {}))
    schemas["Problem"] = problem
    schemas.setdefault("FieldProblem", TypeAdapter(FieldProblem).json_schema(ref_template=REF))
    comps["schemas"] = dict(sorted(schemas.items()))
    comps["securitySchemes"] = copy.deepcopy(SECURITY_SCHEMES)


def _examples(spec: dict) -> None:
    for (path, method), exs in {("/v1/sessions", "post"): examples.UPLOAD_EXAMPLES,
                                ("/v1/networks", "post"): examples.NETWORK_EXAMPLES}.items():
        op = spec.get("paths", {}).get(path, {}).get(method)
        content = (op or {}).get("requestBody", {}).get("content", {}).get("application/json")
        if content is not None:
            content.pop("example", None)
            content["examples"] = copy.deepcopy(exs)


def complete(spec: dict, app: FastAPI) -> dict:
    """``spec`` (FastAPI's document of ``app``, changed in place) made the contract."""
    _components(spec)
    routes = api_routes(app)
    for route in routes:
        for method in route.methods or ():
            op = spec.get("paths", {}).get(route.path_format, {}).get(method.lower())
            if op is not None:
                _complete_operation(op, route)
    _examples(spec)
    used = []
    for ops in spec.get("paths", {}).values():
        for op in ops.values():
            used += [t for t in op.get("tags", []) if t not in used]
    spec["tags"] = [{"name": t, "description": _tag_description(t, routes)} for t in used]
    return spec


def install(app: FastAPI) -> None:
    """Serve :func:`complete`'s document as ``app.openapi()`` (built once, on first use)."""
    built: dict[str, dict] = {}

    def openapi() -> dict:
        if "spec" not in built:
            app.openapi_schema = None
            built["spec"] = complete(copy.deepcopy(FastAPI.openapi(app)), app)
            app.openapi_schema = built["spec"]
        return built["spec"]

    app.openapi = openapi
