"""Request ids, structured logs and Prometheus metrics (filled in by the observability work)."""

from __future__ import annotations

from fastapi import FastAPI


def install(app: FastAPI) -> None:
    """Add the request-id / logging middleware and ``/metrics`` to ``app``."""
