"""Exceptions the numerical core raises for data it cannot or will not solve.

The service maps them to a job's failed state (or a 422 problem body) with the
``field`` and ``reason`` they carry, so a user learns *why* a session was rejected.
"""

from __future__ import annotations


class MetrologyError(ValueError):
    """Base class. ``field`` names the offending input (dotted path), ``reason`` a short code."""

    reason = "invalid"

    def __init__(self, message: str, *, field: str | None = None, reason: str | None = None):
        super().__init__(message)
        self.message = message
        self.field = field
        if reason is not None:
            self.reason = reason


class DataError(MetrologyError):
    """Input arrays of the wrong shape, non-finite values, too few observations."""

    reason = "invalid_data"


class GeometryError(MetrologyError):
    """Degenerate geometry: coplanar stations, rank deficiency, ill-conditioning."""

    reason = "degenerate_geometry"


class ConvergenceError(MetrologyError):
    """The solver did not reach an acceptable solution from any start."""

    reason = "no_convergence"
