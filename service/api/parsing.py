"""Validating uploads without stalling the API: large bodies are parsed in a separate process.

Validation of a multi-megabyte session (JSON decoding, pydantic, CSV tables) is CPU-bound
and holds the GIL for its whole duration, so even from the thread pool it would stall the
event loop (liveness, every other request). Bodies above :data:`INLINE_LIMIT` are therefore
validated in a small process pool; the API process gets back only the envelope it needs to
store the session (network, kind, time, operator, calibration version) or the problem's
error list. Small bodies are validated in the calling thread (a few ms, no IPC).
The worker parses the stored bytes again with the same parser (``parse_upload``).

Before any parser sees a JSON text (the body, or the multipart ``session`` part in
``schemas.csv_tables``) its structure is checked without recursion
(:func:`schemas.budgets.json_structure_error`: nesting depth, keys per object), so no
RecursionError can reach the app. An invalid upload lists at most
:data:`schemas.budgets.MAX_ERRORS` errors, then one ``more_errors`` entry with the count of
the rest; the models' tables fail fast and are re-validated in chunks
(:func:`schemas.sessions.collect_errors`), so a body of a million bad cells costs neither
a million pydantic errors nor a million messages.
"""

from __future__ import annotations

import atexit
import json
import multiprocessing
import threading
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from pydantic import ValidationError

from schemas.budgets import json_structure_error, more_errors
from schemas.csv_tables import TableError, compose_session, is_multipart
from schemas.sessions import collect_errors

#: bodies up to this size are validated in the calling thread
INLINE_LIMIT = 512 * 1024

_pool: ProcessPoolExecutor | None = None
_lock = threading.Lock()


@dataclass(frozen=True)
class _Data:
    calibration_version: Any = None


@dataclass(frozen=True)
class Envelope:
    """What storing a session needs of a validated upload (see ``submit_session``)."""

    network_id: str
    kind: str
    measured_at: datetime | None
    operator: str | None
    data: _Data


def validate(raw: bytes, content_type: str) -> tuple[Envelope | None, list[dict] | None]:
    """(envelope, None) for a valid upload, (None, problem errors) for an invalid one.
    Runs in the caller's process or, via :func:`validate_large`, in the parser pool."""
    from service.api.problems import validation_errors
    from service.usecases.sessions import parse_upload

    multipart = is_multipart(content_type)
    if not multipart:
        structure = json_structure_error(raw, "body")
        if structure is not None:
            return None, [structure]
    try:
        up = parse_upload(raw, content_type)
    except TableError as exc:
        return None, exc.problem_errors()
    except ValidationError as exc:
        def load() -> Any:  # the upload as a Python object, for the tables' errors
            return compose_session(raw, content_type) if multipart else json.loads(raw)

        listed, total = collect_errors(exc.errors(include_url=False), load)
        errors = validation_errors(listed)
        if total > len(listed):
            errors.append(more_errors(total - len(listed)))
        return None, errors
    return Envelope(network_id=up.network_id, kind=up.kind,
                    measured_at=getattr(up, "measured_at", None),
                    operator=getattr(up, "operator", None),
                    data=_Data(getattr(up.data, "calibration_version", None))), None


def _get_pool() -> ProcessPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ProcessPoolExecutor(max_workers=1,
                                        mp_context=multiprocessing.get_context("spawn"))
            atexit.register(shutdown)
        return _pool


def validate_any(raw: bytes, content_type: str) -> tuple[Envelope | None, list[dict] | None]:
    """:func:`validate` inline for small bodies, in the parser process for large ones.
    Blocking: call it from the thread pool."""
    if len(raw) <= INLINE_LIMIT:
        return validate(raw, content_type)
    try:
        return _get_pool().submit(validate, raw, content_type).result()
    except Exception:  # a broken pool (child killed): parse here rather than fail
        _reset()
        return validate(raw, content_type)


def _reset() -> None:
    global _pool
    with _lock:
        if _pool is not None:
            _pool.shutdown(wait=False, cancel_futures=True)
        _pool = None


def shutdown() -> None:
    """Stop the parser process (app shutdown)."""
    _reset()
