"""RFC 9457 problem responses for every error the API returns.

* Database faults (:func:`database_problem`): the server unreachable, gone, timed out, a
  read-only transaction / database, or storage full answer **503** with ``Retry-After``
  (``database_unavailable``, ``database_read_only``, ``storage_full``). A request is one
  transaction (:mod:`service.api.deps`), rolled back on the error, so nothing is half
  stored. A ``DataError`` / ``IntegrityError`` that a use case let through is the input's
  fault: 422 ``invalid_value`` / 409 ``conflict``. Any other database error is a bug: 500.
* Any unexpected exception (:class:`CatchAll`, a pure ASGI middleware inside the request
  id / metrics layer): logged once with its stack and the request id, answered 500
  ``internal`` with ``request_id`` in the body and the ``X-Request-ID`` header, and not
  re-raised, so the server keeps the client's keep-alive connection.
"""

from __future__ import annotations

from typing import Any

import structlog
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy import exc as sa_exc
from starlette.exceptions import HTTPException as StarletteHTTPException

from schemas.budgets import MAX_ERRORS, more_errors
from schemas.sessions import SESSION_KINDS
from service.audit.settings import AuditKeyError
from service.usecases.errors import UseCaseError

PROBLEM = "application/problem+json"
TYPE_BASE = "https://lvmcal.dev/problems/"
REQUEST_ID_HEADER = "X-Request-ID"

error_log = structlog.stdlib.get_logger("lvmcal.errors")

#: seconds a client should wait before retrying, per database fault
RETRY_AFTER_S = {"database_unavailable": 5, "database_read_only": 30, "storage_full": 60}
_TITLES = {"database_unavailable": "Database unavailable",
           "database_read_only": "Database read-only", "storage_full": "Storage full"}
_DETAILS = {"database_unavailable": "the database cannot be reached just now; nothing was "
            "stored, retry after the indicated delay",
            "database_read_only": "the database accepts no writes just now; nothing was "
            "stored, retry after the indicated delay",
            "storage_full": "the database's storage is full; nothing was stored, retry after "
            "the indicated delay"}
#: PostgreSQL SQLSTATEs (or their class, two characters) that mean "not now" rather than a bug
_SQLSTATE_REASONS = {"25006": "database_read_only", "53100": "storage_full",
                     "08": "database_unavailable", "53": "database_unavailable",
                     "57P01": "database_unavailable", "57P02": "database_unavailable",
                     "57P03": "database_unavailable", "57014": "database_unavailable",
                     "40001": "database_unavailable", "40P01": "database_unavailable",
                     "55P03": "database_unavailable", "58030": "database_unavailable"}
#: SQLite messages (lower case) of the same faults
_SQLITE_REASONS = (("readonly database", "database_read_only"),
                   ("read-only", "database_read_only"),
                   ("disk is full", "storage_full"), ("database or disk is full", "storage_full"),
                   ("database is locked", "database_unavailable"),
                   ("unable to open database", "database_unavailable"),
                   ("disk i/o error", "database_unavailable"))


def problem(status: int, title: str, *, detail: str | None = None, instance: str | None = None,
            errors: list[dict] | None = None, type_: str = "about:blank",
            headers: dict | None = None) -> JSONResponse:
    body = {"type": type_, "title": title, "status": status, "detail": detail,
            "instance": instance, "errors": errors or []}
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


def request_id(request_or_scope=None) -> str | None:
    """The request id bound by :mod:`service.api.observability` (else the client's header)."""
    rid = structlog.contextvars.get_contextvars().get("request_id")
    if rid or request_or_scope is None:
        return rid
    headers = request_or_scope.get("headers") or () if isinstance(request_or_scope, dict) \
        else request_or_scope.scope.get("headers") or ()
    raw = next((v for k, v in headers if k == b"x-request-id"), None)
    return raw.decode("latin-1")[:128] if raw else None


def internal_problem(instance: str | None, rid: str | None) -> JSONResponse:
    """The 500 ``internal`` problem, naming the request id its log line carries."""
    body = {"type": TYPE_BASE + "internal", "title": "Internal server error", "status": 500,
            "detail": "an unexpected error; it has been logged with this request's id",
            "instance": instance, "errors": [], "request_id": rid}
    return JSONResponse(body, status_code=500, media_type=PROBLEM,
                        headers={REQUEST_ID_HEADER: rid} if rid else None)


def _sqlstate(orig: BaseException | None) -> str | None:
    code = getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None)
    return code if isinstance(code, str) else None


def classify_database_error(exc: BaseException) -> tuple[int, str] | None:
    """(status, reason) of a database error the client can do something about, or None
    (a bug: 500)."""
    if isinstance(exc, sa_exc.TimeoutError | sa_exc.DisconnectionError):  # pool / connect
        return 503, "database_unavailable"
    if not isinstance(exc, sa_exc.DBAPIError):
        return None
    code = _sqlstate(exc.orig)
    if code:
        reason = _SQLSTATE_REASONS.get(code) or _SQLSTATE_REASONS.get(code[:2])
        if reason:
            return 503, reason
    message = str(exc.orig).lower()
    if "sqlite" in type(exc.orig).__module__:
        for needle, reason in _SQLITE_REASONS:
            if needle in message:
                return 503, reason
    if exc.connection_invalidated or isinstance(exc, sa_exc.OperationalError
                                                | sa_exc.InterfaceError):
        return 503, "database_unavailable"
    if isinstance(exc, sa_exc.IntegrityError):
        return 409, "conflict"
    if isinstance(exc, sa_exc.DataError):  # e.g. a NUL character in a PostgreSQL string
        return 422, "invalid_value"
    return None


def database_problem(exc: BaseException, instance: str | None) -> JSONResponse | None:
    """The problem answering database error ``exc``, or None when it is a bug."""
    kind = classify_database_error(exc)
    if kind is None:
        return None
    status, reason = kind
    if status == 503:
        error_log.warning("database fault", reason=reason, error=type(exc).__name__,
                          message=str(getattr(exc, "orig", exc)).splitlines()[0][:300])
        return problem(503, _TITLES[reason], detail=_DETAILS[reason], instance=instance,
                       type_=TYPE_BASE + reason,
                       headers={"Retry-After": str(RETRY_AFTER_S[reason])})
    error_log.info("request refused by the database", reason=reason,
                   error=type(exc).__name__)
    if status == 409:
        return problem(409, "Conflict", instance=instance, type_=TYPE_BASE + reason,
                       detail="the request conflicts with stored data; nothing was stored")
    return problem(422, "Invalid value", instance=instance, type_=TYPE_BASE + reason,
                   detail="a value cannot be stored (for example a NUL character in a "
                   "string); nothing was stored",
                   errors=[{"field": "body", "reason": reason,
                            "message": "a value the database cannot store"}])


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
        n = len(errs)  # listed up to MAX_ERRORS, the rest counted (like uploads)
        errs = errs[:MAX_ERRORS] + ([more_errors(n - MAX_ERRORS)] if n > MAX_ERRORS else [])
        return problem(422, "Invalid request", detail=f"{n} invalid field(s): "
                       + "; ".join(f"{e['field']}: {e['message']}" for e in errs[:5]),
                       instance=request.url.path, errors=errs,
                       type_=TYPE_BASE + "validation")

    @app.exception_handler(AuditKeyError)
    async def _audit_key(request: Request, exc: AuditKeyError):
        """The process cannot extend the audit chain (no key, or another key than the
        chain's): a deployment fault, nothing stored; the operator must fix the key."""
        error_log.error("audit key unusable", error=str(exc)[:300])
        return problem(503, "Audit key unusable", detail=str(exc)[:500],
                       instance=request.url.path, type_=TYPE_BASE + "audit_key_unusable",
                       headers={"Retry-After": "60"})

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

    @app.exception_handler(sa_exc.SQLAlchemyError)
    async def _database(request: Request, exc: sa_exc.SQLAlchemyError):
        resp = database_problem(exc, request.url.path)
        if resp is not None:
            return resp
        rid = request_id(request)
        error_log.error("unhandled database error", path=request.url.path, exc_info=exc)
        return internal_problem(request.url.path, rid)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        """Last resort, for an exception raised outside :class:`CatchAll` (in an outer
        middleware): still a problem document (Starlette re-raises it afterwards and the
        server logs it)."""
        return internal_problem(request.url.path, request_id(request))

    app.add_middleware(CatchAll)  # install() runs first: innermost of the app's middleware


class CatchAll:
    """Pure ASGI middleware: an exception the app did not turn into a response is logged
    once with its stack and the request id and answered 500 ``internal`` (database faults:
    their 503 / 409 / 422), without re-raising it, so uvicorn keeps the connection open.
    Once the response has started it can only be re-raised (the body is incomplete)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def tracking_send(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except _TooLarge:
            raise  # BodySizeLimit (outside) answers it
        except Exception as exc:
            if started:
                raise
            resp = database_problem(exc, scope.get("path"))
            if resp is None:
                rid = request_id(scope)
                error_log.error("unhandled exception", method=scope.get("method"),
                                path=scope.get("path"), exc_info=exc)
                resp = internal_problem(scope.get("path"), rid)
            await resp(scope, receive, send)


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
