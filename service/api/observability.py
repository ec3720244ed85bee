"""Request ids, the access log and Prometheus metrics of the API.

:class:`RequestObservability` is a pure ASGI middleware (it never reads or buffers a body, so
streaming responses and :class:`service.api.problems.BodySizeLimit` behave as without it).
It is the outermost layer, so even a 413 from the size limit gets a request id, an access
line and a count. Per HTTP request it

* takes the client's ``X-Request-ID`` when it is 1-128 printable ASCII characters, else
  makes one (``uuid4().hex``); binds it as ``request_id`` in :mod:`structlog.contextvars`,
  so every log line written while the request is handled carries it (our code, uvicorn's,
  SQLAlchemy's -- see :mod:`service.logging`); and sends it back in the ``X-Request-ID``
  response header;
* counts the request in ``lvmcal_http_requests_total{method,route,status}`` and times it in
  ``lvmcal_http_request_duration_seconds{method,route}`` (until the last body byte is
  sent). ``route`` is the template the request matched (``/v1/jobs/{job_id}``), never the
  raw path, so the number of series is bounded; a request that matched no route (404, or
  refused before routing) is ``unmatched``, an unknown method ``other``;
* writes one access line (``lvmcal.access``, event ``request``): method, route, path,
  status, duration_ms, client, and the request id.

``GET /metrics`` (:func:`metrics`) serves these with the process' own metrics and the
database gauges of :mod:`service.metrics`. The HTTP metrics belong to the app (its own
registry): with several API processes, Prometheus scrapes each.
"""

from __future__ import annotations

import re
import time
import uuid
from collections.abc import Callable, Iterable, Mapping

import structlog
from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response
from prometheus_client import CollectorRegistry, Counter, Histogram, disable_created_metrics
from prometheus_client.exposition import choose_encoder
from prometheus_client.gc_collector import GCCollector
from prometheus_client.platform_collector import PlatformCollector
from prometheus_client.process_collector import ProcessCollector
from starlette.datastructures import MutableHeaders
from starlette.routing import Match, Mount, Route

from service.metrics import DatabaseCollector

REQUEST_ID_HEADER = "X-Request-ID"
_REQUEST_ID_OK = re.compile(r"[\x20-\x7e]{1,128}")
UNMATCHED = "unmatched"
_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})

access_log = structlog.stdlib.get_logger("lvmcal.access")


def request_id_from(value: str | None) -> str:
    """The client's request id when acceptable (1-128 printable ASCII characters, surrounding
    blanks dropped), else a new one."""
    if value is not None:
        value = value.strip()
        if _REQUEST_ID_OK.fullmatch(value):
            return value
    return uuid.uuid4().hex


def route_template(scope: Mapping, routes: Iterable = ()) -> str:
    """The path template of the route that handled ``scope``, or ``unmatched``.

    FastAPI keeps an included router's route with its path relative to the router and puts
    the full template in its ``effective_route_context``; the app's own API routes carry it
    on ``scope["route"]``. Other routes of the app (``/openapi.json``, the ``/static``
    mount) leave no trace in the scope: they are matched again against ``routes`` (the
    app's top-level routes), with the request's original path."""
    ctx = (scope.get("fastapi") or {}).get("effective_route_context")
    path = getattr(ctx, "path_format", None)
    if not path:
        route = scope.get("route")
        path = getattr(route, "path_format", None) or getattr(route, "path", None)
    if not path:
        path = next((r.path_format for r in routes if isinstance(r, Route | Mount)
                     and r.matches(scope)[0] is not Match.NONE), None)
    return path if isinstance(path, str) and path else UNMATCHED


class HttpMetrics:
    """The API's request metrics, in ``registry``."""

    def __init__(self, registry: CollectorRegistry):
        self.requests = Counter("lvmcal_http_requests", "HTTP requests answered.",
                                ["method", "route", "status"], registry=registry)
        self.duration = Histogram("lvmcal_http_request_duration_seconds",
                                  "Time to answer an HTTP request (last body byte sent), "
                                  "seconds.", ["method", "route"], registry=registry,
                                  buckets=(.005, .01, .025, .05, .1, .25, .5, 1, 2.5, 5, 10,
                                           30, 60))

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        method = method if method in _METHODS else "other"
        self.requests.labels(method, route, str(status)).inc()
        self.duration.labels(method, route).observe(seconds)


class RequestObservability:
    """ASGI middleware: request id, access line and request metrics (module docstring)."""

    def __init__(self, app, metrics: HttpMetrics, routes: Callable[[], Iterable] = tuple):
        self.app, self.metrics, self.routes = app, metrics, routes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        raw = next((v for k, v in scope.get("headers") or () if k == b"x-request-id"), None)
        request_id = request_id_from(raw.decode("latin-1") if raw is not None else None)
        tokens = structlog.contextvars.bind_contextvars(request_id=request_id)
        # what routing may change (a mount moves its prefix into root_path)
        original = {"type": "http", "method": scope["method"], "path": scope["path"],
                    "root_path": scope.get("root_path", "")}
        start = time.perf_counter()
        status = 500  # when the app fails before it starts a response

        async def send_with_id(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                MutableHeaders(scope=message)[REQUEST_ID_HEADER] = request_id
            await send(message)

        failed = False
        try:
            await self.app(scope, receive, send_with_id)
        except BaseException:
            failed = True
            raise
        finally:
            seconds = time.perf_counter() - start
            route = route_template(scope)
            if route == UNMATCHED:
                route = route_template(original, self.routes())
            self.metrics.observe(scope["method"], route, status, seconds)
            client = scope.get("client")
            (access_log.error if status >= 500 else access_log.info)(
                "request", method=scope["method"], route=route, path=scope["path"],
                status=status, duration_ms=round(seconds * 1000, 3),
                client=client[0] if client else None)
            if not failed:
                # after a failure the server logs the exception: keep the id bound for it
                # (the request's task, and so this context, ends there)
                structlog.contextvars.reset_contextvars(**tokens)


def make_registry() -> CollectorRegistry:
    """A registry with the process' collectors and the database gauges."""
    registry = CollectorRegistry()
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    GCCollector(registry=registry)
    registry.register(DatabaseCollector())
    return registry


def install(app: FastAPI) -> None:
    """Add the request-id / logging / metrics middleware (outermost) and ``/metrics``."""
    disable_created_metrics()  # no *_created series beside each counter / histogram
    registry = make_registry()
    app.state.metrics_registry = registry
    app.add_middleware(RequestObservability, metrics=HttpMetrics(registry),
                       routes=lambda: app.routes)

    @app.get("/metrics", include_in_schema=False)
    async def metrics(request: Request) -> Response:
        """Prometheus metrics (text exposition format; OpenMetrics when the scraper asks
        for it in ``Accept``). Public, like liveness: no authentication, no site scope --
        it exposes counts and durations, never ids, names or payloads. The database gauges
        are read now, off the event loop; a failing query leaves its metrics out (and is
        logged), it never turns the scrape into a 500."""
        encoder, content_type = choose_encoder(request.headers.get("accept", ""))
        body = await run_in_threadpool(encoder, registry)
        return Response(body, media_type=None, headers={"Content-Type": content_type})
