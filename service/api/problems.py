"""RFC 9457 problem responses for every error the API returns."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from schemas.sessions import SESSION_KINDS
from service.usecases.errors import UseCaseError

PROBLEM = "application/problem+json"
TYPE_BASE = "https://lvmcal.dev/problems/"


def problem(status: int, title: str, *, detail: str | None = None, instance: str | None = None,
            errors: list[dict] | None = None, type_: str = "about:blank",
            headers: dict | None = None) -> JSONResponse:
    body = {"type": type_, "title": title, "status": status, "detail": detail,
            "instance": instance, "errors": errors or []}
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


def _field_path(loc: tuple[Any, ...], ctx: dict | None) -> str:
    parts = [p for p in loc if p not in ("body",) and p not in SESSION_KINDS]
    if ctx and "field" in ctx:
        parts.append(str(ctx["field"]))
    if ctx and "row" in ctx:
        parts.append(int(ctx["row"]))
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "body"


def validation_errors(errors: list[dict]) -> list[dict]:
    out = []
    for e in errors:
        ctx = e.get("ctx")
        if e.get("type") in ("union_tag_invalid", "union_tag_not_found"):
            ctx = {**(ctx or {}), "field": (ctx or {}).get("discriminator", "kind").strip("'")}
        out.append({"field": _field_path(tuple(e.get("loc", ())), ctx),
                    "reason": e.get("type", "invalid"), "message": e.get("msg", "")})
    return out


def install(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = validation_errors(list(exc.errors()))
        return problem(422, "Invalid request", detail=f"{len(errs)} invalid field(s): "
                       + "; ".join(f"{e['field']}: {e['message']}" for e in errs[:5]),
                       instance=request.url.path, errors=errs,
                       type_=TYPE_BASE + "validation")

    @app.exception_handler(UseCaseError)
    async def _usecase(request: Request, exc: UseCaseError):
        errs = [{"field": exc.field, "reason": exc.reason, "message": exc.detail}] \
            if exc.field else []
        return problem(exc.status, exc.title, detail=exc.detail, instance=request.url.path,
                       errors=errs, type_=TYPE_BASE + exc.reason,
                       headers=dict(exc.headers) or None)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        return problem(exc.status_code, str(exc.detail), instance=request.url.path,
                       headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        """A bug: still a problem document, without the traceback (Starlette re-raises the
        exception after this response, so the server logs it in full)."""
        return problem(500, "Internal server error", instance=request.url.path,
                       detail="an unexpected error; it has been logged",
                       type_=TYPE_BASE + "internal")


class BodySizeLimit:
    """ASGI middleware: refuse bodies above ``max_bytes`` with 413 before the app reads them."""

    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or {}).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            return await self._reject(scope, receive, send)
        seen = 0

        async def limited():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise _TooLarge
            return msg

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await self._reject(scope, receive, send)

    async def _reject(self, scope, receive, send):
        resp = problem(413, "Content too large",
                       detail=f"request body exceeds {self.max_bytes} bytes",
                       instance=scope.get("path"), type_=TYPE_BASE + "too_large",
                       errors=[{"field": "body", "reason": "too_large",
                                "message": f"limit is {self.max_bytes} bytes"}])
        await resp(scope, receive, send)


class _TooLarge(Exception):
    pass
