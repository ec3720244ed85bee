"""One cursor convention for every list: ``{items, next_cursor}``; pass ``cursor`` back.

A cursor is opaque to clients: base64url of a JSON array holding the sort key of the last
item of the previous page (keyset pagination: stable under inserts, no OFFSET). A cursor
that was not produced by the list answers 422 ``bad_cursor`` naming the field ``cursor``.
"""

from __future__ import annotations

import base64
import binascii
import json
from datetime import datetime
from typing import Annotated, Any

from fastapi import Query

from service.usecases.errors import Unprocessable

Cursor = Annotated[str | None, Query(max_length=300, description="next_cursor of the "
                                     "previous page (opaque)")]
_INT_MAX = 2**63 - 1


def encode_cursor(*key: Any) -> str:
    """The cursor after an item whose sort key is ``key`` (str, int or datetime parts)."""
    parts = [k.isoformat() if isinstance(k, datetime) else k for k in key]
    return base64.urlsafe_b64encode(json.dumps(parts, separators=(",", ":")).encode()
                                    ).decode().rstrip("=")


def decode_cursor(cursor: str | None, *types: type) -> Any:
    """The sort key in ``cursor`` as ``types`` (one type: the value; several: a tuple);
    None when no cursor was given; 422 ``bad_cursor`` when it is not one of ours."""
    if cursor is None:
        return None
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        parts = json.loads(raw)
        if not isinstance(parts, list) or len(parts) != len(types):
            raise ValueError
        out = []
        for value, kind in zip(parts, types, strict=True):
            if kind is datetime:
                value = datetime.fromisoformat(value)
                if value.tzinfo is None:
                    raise ValueError
            elif kind is int:
                if type(value) is not int or not 0 <= value <= _INT_MAX:
                    raise ValueError
            elif type(value) is not kind or (kind is str and "\x00" in value):
                raise ValueError
            out.append(value)
    except (ValueError, TypeError, UnicodeDecodeError, binascii.Error, RecursionError):
        raise Unprocessable("cursor is not a next_cursor of this list", field="cursor",
                            reason="bad_cursor") from None
    return out[0] if len(out) == 1 else tuple(out)
