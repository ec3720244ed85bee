"""Small batched linear-algebra helpers (no Python loops over points)."""

from __future__ import annotations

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
