"""Validation of the self-calibration inputs and assembly of the :class:`Problem`.

:func:`build_problem` checks the length / distance tables and their sigmas (shapes, finite,
positive, >= 3 readings per target, enough readings for the unknowns) and returns the
problem with its a-priori weights.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from metrology.errors import DataError, GeometryError
from metrology.multilateration._checks import check_counts
from metrology.multilateration._problem import Problem, cols321


def as_table(x: Any, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    try:
        a = np.array(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{name} must be a numeric (m, n) array: {exc}", field=name) from exc
    if a.ndim != 2:
        raise DataError(f"{name} must be 2-D (targets x stations), got shape {a.shape}",
                        field=name, reason="bad_shape")
    if shape is not None and a.shape != shape:
        raise DataError(f"{name} has shape {a.shape}, expected {shape}", field=name,
                        reason="bad_shape")
    if np.isinf(a).any():
        raise DataError(f"{name} contains infinite values (use NaN for a missing reading)",
                        field=name, reason="non_finite")
    return a


def sigma_table(sigma: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    s = np.asarray(sigma, dtype=float)
    n = shape[1]
    if s.ndim == 0:
        v = float(s)
        if not (math.isfinite(v) and v > 0):
            raise DataError(f"{name} must be positive and finite", field=name,
                            reason="bad_sigma")
        return np.full(shape, v)
    elif s.shape == (n,):
        s = np.broadcast_to(s, shape).copy()
    elif s.shape != shape:
        raise DataError(f"{name} must be a scalar, (n,) per station or (m, n), got {s.shape}",
                        field=name, reason="bad_shape")
    if not np.all(np.isfinite(s) & (s > 0)):
        raise DataError(f"{name} must be positive and finite", field=name, reason="bad_sigma")
    return s


def build_problem(lengths: Any, sigma: Any, absolute: Any | None, absolute_sigma: Any | None
                  ) -> tuple[Problem, np.ndarray]:
    """The validated :class:`Problem` and its a-priori weights w0 (m, K) (0 = absent).

    Arguments as in :func:`metrology.multilateration.selfcal.self_calibrate`.
    """
    L = as_table(lengths, "lengths")
    m, n = L.shape
    if n < 4:
        raise GeometryError(f"self-calibration needs at least 4 stations, got {n}",
                            field="lengths", reason="too_few_stations")
    sig = sigma_table(sigma, (m, n), "sigma")
    has_abs = absolute is not None
    if has_abs:
        A = as_table(absolute, "absolute", (m, n))
        sig_a = sigma_table(sigma if absolute_sigma is None else absolute_sigma, (m, n),
                            "absolute_sigma")
        y = np.concatenate([L, A], axis=1)
        sg = np.concatenate([sig, sig_a], axis=1)
    else:
        y, sg = L, sig
    valid = np.isfinite(y)
    all_valid = bool(valid.all())
    if not all_valid:
        per_target = valid.sum(axis=1)
        few = np.flatnonzero(per_target < 3)
        if few.size:
            raise DataError(
                f"target(s) {', '.join(str(j + 1) for j in few[:10])} have fewer than 3 "
                "readings (a target needs >= 3 to be located)", field="lengths",
                reason="too_few_readings")
        check_counts(valid, n, np.ones(m, bool), y.shape[1])
        sg = np.where(valid, sg, np.nan)
        w0 = np.where(valid, 1.0 / np.where(valid, sg, 1.0) ** 2, 0.0)
    else:
        if m * y.shape[1] < 3 * m + 3 * n - 3:
            check_counts(valid, n, np.ones(m, bool), y.shape[1])
        w0 = 1.0 / (sg * sg)
    return Problem(y, sg, valid, n, has_abs, cols321(n), all_valid), w0
