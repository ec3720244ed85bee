"""Helpers shared by the job runners: wire lists -> arrays in mm / rad, reference checks."""

from __future__ import annotations

import numpy as np


def readings(rows, scale: float = 1.0) -> np.ndarray:
    """Nested lists with None for missing readings -> float array with NaN, scaled."""
    return np.array(rows, dtype=float) * scale


def reference_checks(points: np.ndarray, covariances: np.ndarray, refs, scale: float,
                     ids: list[str] | None = None, k: float = 2.0) -> list[dict]:
    """Errors against independently known points, with E_n = |e| / U(e).

    U is the expanded (k=2) uncertainty of the difference along the error direction:
    u^2 = e^T (C_measured + u_ref^2 I) e / |e|^2, both in mm.
    """
    out = []
    for r in refs:
        p, c = points[r.index], covariances[r.index]
        truth = np.asarray(r.coordinates, float) * scale
        e = p - truth
        norm = float(np.linalg.norm(e))
        u_ref = r.uncertainty * scale
        cov = c + u_ref**2 * np.eye(3)
        u_dir = float(np.sqrt(e @ cov @ e / norm**2)) if norm > 0 else float(
            np.sqrt(np.trace(cov) / 3))
        out.append({"index": r.index, "id": ids[r.index] if ids else None,
                    "error": e.tolist(), "error_norm": norm, "expanded_uncertainty": k * u_dir,
                    "en": norm / (k * u_dir) if u_dir > 0 else None})
    return out


def wire_fields(mapping: dict[str, str]):
    """Decorator: rename the engine's ``field`` of a MetrologyError to the upload's path."""
    import functools

    from metrology.errors import MetrologyError

    def deco(fn):
        @functools.wraps(fn)
        def run(ctx):
            try:
                return fn(ctx)
            except MetrologyError as exc:
                if exc.field:
                    head = exc.field.split("[")[0].split(".")[0]
                    if head in mapping:
                        exc.field = mapping[head] + exc.field[len(head):]
                raise
        return run

    return deco
