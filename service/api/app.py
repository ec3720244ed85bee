"""The FastAPI application: everything under /v1, RFC 9457 problems, OpenAPI with examples."""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import APIRouter, FastAPI
from fastapi.routing import APIRoute

import metrology
from schemas.sessions import SessionUpload
from service.api import observability, problems
from service.api.routes import health, jobs, networks
from service.settings import get_settings

DESCRIPTION = """
Calibration and positioning for large-volume metrology: laser-tracker multilateration
networks and rotating-laser-plane systems (wMPS / iGPS).

Upload a session (`POST /v1/sessions`, answered 202 with the job's location), poll the job
(`GET /v1/jobs/{id}`), read its result and QA report. Lengths in mm and angles in rad
unless a session's `units` say otherwise. Errors are RFC 9457 problem documents.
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
                  lifespan=lifespan, generate_unique_id_function=operation_id)
    problems.install(app)
    v1 = APIRouter(prefix="/v1")
    for r in (health.router, networks.router, jobs.router, *_extra_routers()):
        v1.include_router(r)
    app.include_router(v1)
    app.add_middleware(problems.BodySizeLimit, max_bytes=settings.max_body_bytes)
    observability.install(app)

    original = app.openapi

    def openapi() -> dict:  # publish the upload union under a stable name
        if app.openapi_schema:
            return app.openapi_schema
        schema = original()
        from pydantic import TypeAdapter

        upload = TypeAdapter(SessionUpload).json_schema(ref_template="#/components/schemas/{model}")
        defs = upload.pop("$defs", {})
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        comps.update(defs)
        comps["SessionUpload"] = upload
        return schema

    app.openapi = openapi
    return app
