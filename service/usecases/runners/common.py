"""Helpers shared by the job runners: wire lists -> arrays in mm / rad, reference checks."""

from __future__ import annotations

import numpy as np
from scipy import stats


def readings(rows, scale: float = 1.0) -> np.ndarray:
    """Nested lists with None for missing readings -> float array with NaN, scaled."""
    return np.array(rows, dtype=float) * scale


def content_seed(session_sha256: str, given: int | None) -> int:
    """The random seed of a job: the session's own ``seed`` if it gives one, else the first
    64 bits of its SHA-256, so the same upload gives the same bytes on every run (replay)."""
    return int(given) if given is not None else int(session_sha256[:16], 16)


def reference_checks(points: np.ndarray, covariances: np.ndarray, refs, scale: float,
                     ids: list[str] | None = None) -> list[dict]:
    """Errors against independently known points, with E_n = |error| / expanded uncertainty.

    The difference e = measured - reference (mm) has covariance C = C_measured + u_ref^2 I.
    ``en`` is the 3-D figure: the Mahalanobis length sqrt(e^T C^-1 e) over k = 2.796, the
    coverage factor of a 95 % region in 3 dimensions, so a correct covariance gives
    en <= 1 for 95 % of points (a k = 2 figure along the error direction would flag about a
    quarter of them). ``en_axes`` are the per-coordinate figures |e_i| / (2 sqrt(C_ii)).
    ``expanded_uncertainty`` is k sqrt(e^T C e / |e|^2), the 95 % size along the error.
    """
    k3 = float(np.sqrt(stats.chi2.ppf(0.95, 3)))
    out = []
    for r in refs:
        p, c = points[r.index], covariances[r.index]
        truth = np.asarray(r.coordinates, float) * scale
        e = p - truth
        norm = float(np.linalg.norm(e))
        cov = c + (r.uncertainty * scale) ** 2 * np.eye(3)
        if not np.all(np.isfinite(e)):
            out.append({"index": r.index, "id": ids[r.index] if ids else None, "error": None,
                        "error_norm": None, "expanded_uncertainty": None, "en": None,
                        "en_axes": None, "note": "point not solved"})
            continue
        maha = float(np.sqrt(e @ np.linalg.solve(cov, e)))
        u_dir = float(np.sqrt(e @ cov @ e / norm**2)) if norm > 0 else float(
            np.sqrt(np.trace(cov) / 3))
        out.append({"index": r.index, "id": ids[r.index] if ids else None,
                    "error": e.tolist(), "error_norm": norm,
                    "expanded_uncertainty": k3 * u_dir, "coverage_factor": k3,
                    "en": maha / k3,
                    "en_axes": (np.abs(e) / (2.0 * np.sqrt(np.diag(cov)))).tolist()})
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
