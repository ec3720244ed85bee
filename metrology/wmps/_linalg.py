"""Small batched linear-algebra helpers (no Python loops over points)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from metrology.adjustment.schur import inv_sym3_unguarded


def inv3_sym(N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and determinant of a stack (k, 3, 3) of symmetric matrices (cofactor formula).

    Singular matrices give inf/NaN entries; callers check ``det`` or the condition first.
    The shared :func:`metrology.adjustment.schur.inv_sym3_unguarded`.
    """
    return inv_sym3_unguarded(N)


def solve3_sym(Ninv: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``Ninv @ g`` for stacks (k,3,3), (k,3)."""
    return np.einsum("kij,kj->ki", Ninv, g)


def jsonable(x: Any) -> Any:
    """Convert numpy containers/scalars to JSON-able Python objects; NaN/inf -> None."""
    if isinstance(x, np.ndarray):
        if x.ndim == 0:
            return jsonable(x.item())
        if x.dtype.kind in "fc":
            return [jsonable(v) for v in x] if x.ndim > 1 else [
                None if not math.isfinite(v) else float(v) for v in x.tolist()]
        return x.tolist()
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    return x


def from_jsonable(x: Any) -> np.ndarray:
    """Nested lists with None (for NaN) -> float array."""
    def conv(v: Any) -> Any:
        if isinstance(v, list):
            return [conv(w) for w in v]
        return np.nan if v is None else v
    return np.array(conv(x), dtype=float)
