"""Liveness (the process answers) and readiness (database and broker reachable)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from service.db.engine import get_engine
from service.settings import get_settings

router = APIRouter(prefix="/health", tags=["health"])


@router.get("/live", summary="Liveness")
def live() -> dict:
    return {"status": "ok"}


@router.get("/ready", summary="Readiness: database and broker reachable")
def ready() -> JSONResponse:
    checks: dict[str, str] = {}
    try:
        with get_engine().connect() as conn:
            conn.execute(text("SELECT 1 FROM alembic_version"))
        checks["database"] = "ok"
    except Exception as exc:
        checks["database"] = f"error: {type(exc).__name__}"
    settings = get_settings()
    if settings.distributed:
        try:
            import redis

            redis.Redis.from_url(settings.broker_url, socket_timeout=2).ping()
            checks["broker"] = "ok"
        except Exception as exc:
            checks["broker"] = f"error: {type(exc).__name__}"
    else:
        checks["broker"] = "embedded (database queue)"
    ok = all(v == "ok" or v.startswith("embedded") for v in checks.values())
    return JSONResponse({"status": "ready" if ok else "not ready", "checks": checks},
                        status_code=200 if ok else 503)
