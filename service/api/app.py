"""The FastAPI application: everything under /v1, RFC 9457 problems, the OpenAPI contract
(:mod:`service.api.openapi`) and its documentation served offline (/docs, /redoc)."""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles

import metrology
from service.api import observability, openapi, problems
from service.api.routes import health, jobs, networks
from service.settings import get_settings

STATIC = Path(__file__).resolve().parent / "static"

DESCRIPTION = """
Calibration and positioning for large-volume metrology: laser-tracker multilateration
networks and rotating-laser-plane systems (wMPS / iGPS).

Upload a session (`POST /v1/sessions`, answered 202 with the job's location), poll the job
(`GET /v1/jobs/{id}`), read its result and QA report. Lengths in mm and angles in rad
unless a session's `units` say otherwise. Errors are RFC 9457 problem documents
(`application/problem+json`): `errors[]` name the field and the reason.

**Authentication.** Send an API key as `Authorization: Bearer <key>` (or `X-API-Key`); each
operation names the permission it needs, and the roles that hold it. While the service has
no key at all it runs in open development mode (loopback only): `X-Actor`, `X-Roles` and
`X-Site` headers say who calls. Public, without a key: `/v1/health/*`, this document
(`/openapi.json`) and its renderings `/docs` (Swagger UI) and `/redoc`, served with their
assets by the service itself (`/static/...`, no internet needed).
"""


def _extra_routers() -> list[APIRouter]:
    """Routers of optional feature packages (registry, audit, reports) when present."""
    out = []
    for mod in ("service.api.routes.versions", "service.api.routes.audit",
                "service.api.routes.reports", "service.api.routes.exports",
                "service.api.routes.webhooks", "service.api.routes.keys"):
        try:
            out.append(__import__(mod, fromlist=["router"]).router)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
    return out


#: operationIds a generated client names its methods by: the handler's name, made explicit
#: where the name alone would be ambiguous in a client
OPERATION_IDS = {"live": "liveness", "ready": "readiness", "diff": "diff_versions",
                 "drift": "get_drift", "verify": "verify_audit_chain",
                 "get_events": "list_audit_events", "approve": "approve_version",
                 "reject": "reject_version", "retire": "retire_version",
                 "activate": "activate_version", "get_record": "get_version_record",
                 "get_active": "get_active_version", "get_covariance": "get_version_covariance"}


def operation_id(route: APIRoute) -> str:
    """Stable, readable operationIds (not FastAPI's generated ``name_path_method``)."""
    return OPERATION_IDS.get(route.name, route.name)


def create_app(*, reconciler: bool | None = None) -> FastAPI:
    settings = get_settings()
    run_reconciler = settings.distributed if reconciler is None else reconciler

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        from service.dispatch import Reconciler

        rec = Reconciler().start() if run_reconciler else None
        yield
        if rec:
            rec.stop()
        from service.api import parsing

        parsing.shutdown()

    app = FastAPI(title="lvmcal", version=metrology.__version__, description=DESCRIPTION,
                  lifespan=lifespan, generate_unique_id_function=operation_id,
                  docs_url=None, redoc_url=None)
    problems.install(app)
    v1 = APIRouter(prefix="/v1")
    for r in (health.router, networks.router, jobs.router, *_extra_routers()):
        v1.include_router(r)
    app.include_router(v1)
    app.add_middleware(problems.BodySizeLimit, max_bytes=settings.max_body_bytes)
    observability.install(app)

    openapi.install(app)
    _install_docs(app)
    from service import console

    console.install(app)
    return app


def _install_docs(app: FastAPI) -> None:
    """/docs and /redoc from the vendored assets (public: no key; nothing from a CDN)."""
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    def url(request: Request, path: str) -> str:  # behind a proxy prefix too
        return request.scope.get("root_path", "").rstrip("/") + path

    @app.get("/docs", include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=url(request, app.openapi_url), title=f"{app.title} {app.version} - API",
            swagger_js_url=url(request, "/static/swagger-ui/swagger-ui-bundle.js"),
            swagger_css_url=url(request, "/static/swagger-ui/swagger-ui.css"),
            swagger_favicon_url=url(request, "/static/swagger-ui/favicon-32x32.png"),
            swagger_ui_parameters={"validatorUrl": None})

    @app.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        return get_redoc_html(
            openapi_url=url(request, app.openapi_url),
            title=f"{app.title} {app.version} - API reference",
            redoc_js_url=url(request, "/static/redoc/redoc.standalone.js"),
            redoc_favicon_url=url(request, "/static/swagger-ui/favicon-32x32.png"),
            with_google_fonts=False)
