"""JSON values that read back as they were written, on SQLite and on PostgreSQL.

PostgreSQL's JSONB stores numbers as ``numeric``, which has no negative zero and keeps no
exponent: ``-0.0`` reads back as ``0.0``, and a float that ``json`` writes with an exponent
and no fraction (``1.5e+300``, ``1e+16``) reads back as an int. A hash over such a value
(a calibration version's ``content_sha256``) would then not verify on PostgreSQL although
nothing was changed. So content that is hashed is stored in :func:`stored_form` and hashed
in :func:`hashed_form`, which agree before and after any backend's round trip.
"""

from __future__ import annotations

from typing import Any

#: ints beyond this are floats that JSONB gave back without their decimal point
_EXACT_INT = 2**53


def stored_form(value: Any) -> Any:
    """``value`` with every -0.0 made 0.0 (recursively through dicts, lists, tuples)."""
    if isinstance(value, float):
        return 0.0 if value == 0.0 else value
    if isinstance(value, dict):
        return {k: stored_form(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [stored_form(v) for v in value]
    return value


def hashed_form(value: Any) -> Any:
    """``value`` with every int beyond 2**53 (a float as JSONB returns it) made a float."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= _EXACT_INT:
        return float(value)
    if isinstance(value, dict):
        return {k: hashed_form(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [hashed_form(v) for v in value]
    return value
