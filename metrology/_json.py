"""JSON helpers shared by the engines' ``to_dict`` / ``from_dict``: numpy -> plain Python.

Floats that are NaN or infinite become ``None`` (JSON has no NaN); :func:`array_or_nan`
reverses that for numeric arrays.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def jsonable(obj: Any) -> Any:
    """Recursively convert ``obj`` to JSON-able Python (lists, floats, ints, str, None)."""
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "f":
            lst = obj.tolist()
            return lst if np.all(np.isfinite(obj)) else _clean(lst)
        if obj.dtype.kind == "O":
            return jsonable(obj.tolist())
        return obj.tolist()
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def _clean(x: Any) -> Any:
    if isinstance(x, list):
        return [_clean(v) for v in x]
    return x if math.isfinite(x) else None


def array_or_nan(x: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Inverse of :func:`jsonable` for numeric arrays: nested lists with None -> float, NaN."""
    if x is None:
        return np.full(shape or (), np.nan)
    a = np.array(x, dtype=object)
    a = np.where(a == None, np.nan, a).astype(float)  # noqa: E711
    return a if shape is None else a.reshape(shape)
