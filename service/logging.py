"""Structured logs: one JSON object per line from every logger, secrets masked.

:func:`configure_logging` routes *structlog* and the standard library's :mod:`logging`
(uvicorn, Celery, Alembic, SQLAlchemy and our own ``logging.getLogger(__name__)`` calls)
through one :class:`structlog.stdlib.ProcessorFormatter` on the root logger's stderr handler,
so every line carries

* ``timestamp`` (ISO 8601, UTC), ``level``, ``logger``, ``event``;
* whatever is bound in :mod:`structlog.contextvars` where the call happened: ``request_id``
  during an HTTP request (:mod:`service.api.observability`), ``job_id`` while a worker runs a
  job (:mod:`workers.embedded`, :mod:`workers.tasks`);
* an exception as a structured stack (``exception``: a list of ``{exc_type, exc_value,
  frames: [{filename, lineno, name}]}``), without locals.

``LVMCAL_LOG_FORMAT=console`` switches to structlog's human-readable lines (development);
``LVMCAL_LOG_LEVEL`` sets the level (default ``INFO``). Both are read here, from the
environment, when the arguments are not given.

:func:`mask_secrets` runs last before rendering, on every value of the event dict (nested
dicts, lists, the exception's messages): passwords in URLs (``postgresql+psycopg://user:***
@host/db``, ``redis://:***@host``), ``password=`` pairs, ``Authorization`` / ``X-API-Key``
header values, and the values of keys named like a credential.

The API's access log is written by :mod:`service.api.observability` (one line per request
with the route template, status, duration and request id); uvicorn's own access log is off in
:func:`uvicorn_log_config`, the ``log_config`` the CLI gives to ``uvicorn.run``.
"""

from __future__ import annotations

import logging
import logging.config
import os
import re
import sys
from typing import Any

import structlog
from structlog.tracebacks import ExceptionDictTransformer

FORMAT_ENV = "LVMCAL_LOG_FORMAT"
LEVEL_ENV = "LVMCAL_LOG_LEVEL"
MASK = "***"

# scheme://user:PASSWORD@ -- the user part may be empty (redis://:pw@host); the password
# ends at the first "@" (SQLAlchemy / libpq / redis URLs percent-encode a literal "@")
_URL_PASSWORD = re.compile(r"(?P<keep>\b[a-z][a-z0-9+.\-]*://[^\s:/@]*:)[^\s@]+?(?=@)", re.I)
# "Authorization: Bearer abc", "x-api-key=abc", "'authorization': 'Basic abc'"
_HEADER_VALUE = re.compile(
    r"(?P<keep>\b(?:proxy-)?authorization|\bx-api-key|\bapi[-_]key)"
    r"(?P<sep>['\"]?\s*[:=]\s*['\"]?)(?P<scheme>(?:bearer|basic|token|digest)\s+)?"
    r"[^\s'\",;}&]+", re.I)
# libpq-style "password=secret" (DSNs, key=value strings)
_PASSWORD_PAIR = re.compile(r"(?P<keep>\b(?:password|passwd|pwd)\s*=\s*['\"]?)[^\s'\",;}&]+",
                            re.I)
#: keys (case-insensitive, "_" = "-") whose values are always masked
SECRET_KEYS = frozenset({"authorization", "proxy-authorization", "x-api-key", "api-key",
                         "password", "passwd", "secret", "token", "api-token", "cookie",
                         "set-cookie"})
_MAX_DEPTH = 12


def _secret_key(key: object) -> bool:
    if isinstance(key, bytes):
        key = key.decode("latin-1")
    return isinstance(key, str) and key.lower().replace("_", "-") in SECRET_KEYS


def mask_text(text: str) -> str:
    """``text`` with URL passwords, ``password=`` values and credential headers masked."""
    if "://" in text:
        text = _URL_PASSWORD.sub(rf"\g<keep>{MASK}", text)
    text = _HEADER_VALUE.sub(rf"\g<keep>\g<sep>\g<scheme>{MASK}", text)
    return _PASSWORD_PAIR.sub(rf"\g<keep>{MASK}", text)


def mask(value: Any, _depth: int = 0) -> Any:
    """``value`` with every secret masked: strings (:func:`mask_text`), the values of
    credential keys in mappings, ``(name, value)`` header pairs, recursively."""
    if isinstance(value, str):
        return mask_text(value)
    if _depth > _MAX_DEPTH:
        return value
    if isinstance(value, dict):
        return {k: MASK if _secret_key(k) and v is not None else mask(v, _depth + 1)
                for k, v in value.items()}
    if isinstance(value, list | tuple):
        if len(value) == 2 and _secret_key(value[0]):  # an ASGI / httpx header pair
            return type(value)((value[0], MASK))
        return type(value)(mask(v, _depth + 1) for v in value)
    return value


def mask_secrets(_logger: Any, _method: str, event_dict: dict) -> dict:
    """structlog processor: :func:`mask` over the whole event dict."""
    return mask(event_dict)


_FIRST_KEYS = ("timestamp", "level", "logger", "event", "request_id", "job_id")


def _keys_first(_logger: Any, _method: str, event_dict: dict) -> dict:
    """The common keys first, so that lines read alike (JSON objects are unordered)."""
    head = {k: event_dict.pop(k) for k in _FIRST_KEYS if k in event_dict}
    return {**head, **event_dict}


def _format_and_level(json: bool | None, level: str | int | None) -> tuple[bool, int]:
    if json is None:
        fmt = os.environ.get(FORMAT_ENV, "json").strip().lower() or "json"
        if fmt not in ("json", "console"):
            raise ValueError(f"{FORMAT_ENV} must be json or console, got {fmt!r}")
        json = fmt == "json"
    if level is None:
        level = os.environ.get(LEVEL_ENV, "INFO")
    if isinstance(level, str):
        name = level.strip().upper()
        level = logging.getLevelNamesMapping().get(name)
        if level is None:
            raise ValueError(f"unknown log level {name!r}")
    return json, int(level)


def _shared_processors() -> list:
    """What every line gets, from structlog and from the standard library alike."""
    return [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_log_level,
        structlog.stdlib.add_logger_name,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]


def _formatter(json: bool) -> dict:
    if json:
        render = [structlog.processors.ExceptionRenderer(
                      ExceptionDictTransformer(show_locals=False)),
                  mask_secrets, _keys_first, structlog.processors.JSONRenderer(default=str)]
    else:  # the traceback as text, so that it is masked like the rest
        render = [structlog.processors.format_exc_info, mask_secrets,
                  structlog.dev.ConsoleRenderer(colors=sys.stderr.isatty())]
    return {"()": structlog.stdlib.ProcessorFormatter,
            "foreign_pre_chain": _shared_processors(),
            "processors": [structlog.stdlib.ProcessorFormatter.remove_processors_meta,
                           *render]}


def logging_config(json: bool | None = None, level: str | int | None = None) -> dict:
    """The :func:`logging.config.dictConfig` of the service: the root logger writes through
    the structured formatter to stderr; uvicorn's loggers propagate to it; uvicorn's access
    log is off (the API's middleware writes one line per request instead)."""
    json, level = _format_and_level(json, level)
    propagate = {"handlers": [], "propagate": True}
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"lvmcal": _formatter(json)},
        "handlers": {"lvmcal": {"class": "logging.StreamHandler", "formatter": "lvmcal",
                                "stream": "ext://sys.stderr"}},
        "root": {"handlers": ["lvmcal"], "level": level},
        "loggers": {
            "uvicorn": {**propagate, "level": level},
            "uvicorn.error": {**propagate, "level": level},
            "uvicorn.access": {"handlers": [], "propagate": False, "level": "WARNING"},
            "celery": {**propagate, "level": level},
            "alembic": {**propagate, "level": level},
            "httpx": {**propagate, "level": "WARNING"},
            "httpcore": {**propagate, "level": "WARNING"},
        },
    }


def configure_logging(json: bool | None = None, level: str | int | None = None) -> None:
    """Structured logging for this process (call once, first thing in a command).

    ``json``: True = one JSON object per line, False = console lines; None = from
    ``LVMCAL_LOG_FORMAT`` (``json`` unless it says ``console``). ``level``: a name or a
    number; None = from ``LVMCAL_LOG_LEVEL`` (``INFO``)."""
    config = logging_config(json, level)
    structlog.configure(
        processors=[*_shared_processors(),
                    structlog.stdlib.PositionalArgumentsFormatter(),
                    structlog.processors.StackInfoRenderer(),
                    structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=True,
    )
    logging.config.dictConfig(config)
    logging.captureWarnings(True)


def uvicorn_log_config(json: bool | None = None, level: str | int | None = None) -> dict:
    """``log_config`` for ``uvicorn.run``: the same configuration as
    :func:`configure_logging` (uvicorn applies it with ``dictConfig`` when it starts, so
    its lines come out structured too), with uvicorn's access log off."""
    return logging_config(json, level)
