"""The self-calibration problem as the solver holds it.

:class:`Problem` bundles the observation table (relative lengths, optionally followed by the
absolute distances), its a-priori sigmas and validity mask; :func:`cols321` and
:func:`cached_parameter_names` are the (cached) columns and names of the estimated system
parameters in the 321 datum / a given datum.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from metrology.multilateration.model import free_columns, parameter_names


@dataclass
class Problem:
    """Observation table of one self-calibration: K = n relative-length slots per target,
    followed by n absolute-distance slots when ``absolute``."""

    y: np.ndarray  # (m, K)
    sig: np.ndarray  # (m, K) a-priori sigma (NaN where absent)
    valid: np.ndarray  # (m, K)
    n: int
    absolute: bool
    cols: np.ndarray  # 321 columns
    all_valid: bool = False  # every slot has a reading

    @property
    def K(self) -> int:
        return self.y.shape[1]


@lru_cache(maxsize=64)
def cached_parameter_names(n: int, datum: str) -> tuple[str, ...]:
    """:func:`~metrology.multilateration.model.parameter_names` as a (cached) tuple."""
    return tuple(parameter_names(n, datum))


@lru_cache(maxsize=64)
def cols321(n: int) -> np.ndarray:
    """Columns of q estimated in the 321 datum (cached, read-only)."""
    c = free_columns(n, "321")
    c.flags.writeable = False
    return c
