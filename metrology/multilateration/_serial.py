"""JSON helpers: numpy arrays and scalars -> plain lists/floats, NaN/inf -> None."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def jsonable(obj: Any) -> Any:
    """Recursively convert ``obj`` to JSON-able Python (lists, floats, ints, None)."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, np.ndarray):
        if obj.dtype == bool:
            return obj.tolist()
        if np.issubdtype(obj.dtype, np.integer):
            return obj.tolist()
        a = obj.astype(float)
        lst = a.tolist()
        if np.all(np.isfinite(a)):
            return lst
        return _clean(lst)
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def _clean(x: Any) -> Any:
    if isinstance(x, list):
        return [_clean(v) for v in x]
    return x if math.isfinite(x) else None


def array_or_nan(x: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Inverse of :func:`jsonable` for numeric arrays: None -> NaN."""
    if x is None:
        return np.full(shape or (), np.nan)
    a = np.array(x, dtype=object)
    a = np.where(a == None, np.nan, a).astype(float)  # noqa: E711
    return a if shape is None else a.reshape(shape)
