"""The web console: server-rendered pages under ``/console`` for reviewers, metrologists
and auditors, beside the API and through the same use cases, keys, roles and sites.

* :mod:`.auth` -- sign in with an API key, server-side sessions, HttpOnly cookie, CSRF;
* :mod:`.pages` -- the pages (networks, history and drift, version with report, record,
  diff and review, jobs, audit chain);
* :mod:`.plots` -- the drift figure (inline SVG); :mod:`.format` -- Jinja filters.

No script and nothing from another host: the pages work on a plant network without
internet. The routes are outside the OpenAPI document (they are not the API).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

STATIC = Path(__file__).resolve().parent / "static"


def install(app: FastAPI) -> None:
    """Mount the console's pages and its stylesheet on ``app``."""
    from service.console.pages import router

    app.mount("/console/static", StaticFiles(directory=STATIC), name="console-static")
    app.include_router(router)

    @app.get("/console", include_in_schema=False)
    def console_root() -> RedirectResponse:
        return RedirectResponse("/console/", 308)
