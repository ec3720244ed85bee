"""Helpers shared by the job runners (:mod:`service.kinds`): wire lists -> arrays in mm / rad,
reference checks, the units of results, field names of engine errors."""

from __future__ import annotations

import numpy as np

from metrology.adjustment.coverage import (
    PROBABILITY,
    coverage_factor,
    coverage_factors,
    effective_dof,
)

#: Units of every stored job result (lengths mm, angles rad).
UNITS = {"length": "mm", "angle": "rad"}


def readings(rows, scale: float = 1.0) -> np.ndarray:
    """Nested lists with None for missing readings -> float array with NaN, scaled."""
    return np.array(rows, dtype=float) * scale


def content_seed(session_sha256: str, given: int | None) -> int:
    """The random seed of a job: the session's own ``seed`` if it gives one, else the first
    64 bits of its SHA-256, so the same upload gives the same bytes on every run (replay)."""
    return int(given) if given is not None else int(session_sha256[:16], 16)


def reference_checks(points: np.ndarray, covariances: np.ndarray, refs, scale: float,
                     ids: list[str] | None = None, *, dof=None, dof_axes=None) -> list[dict]:
    """Errors against independently known points, with E_n = |error| / expanded uncertainty.

    Coverage convention (docs/DESIGN.md, "Coverage convention"): 95 %, with factors that
    account for the dof of the covariance's variance factor.  The difference
    e = measured - reference (mm) has covariance C = C_measured + u_ref^2 I; the reference's
    u_ref is taken as exactly known (infinite dof), the measured covariance has ``dof``
    (per point (k,) or scalar; None / inf: a-priori covariance), so C has the
    Welch-Satterthwaite dof nu = 3 f / tr((C^-1 C_measured)^2).

    ``en`` is the 3-D figure: the Mahalanobis length sqrt(e^T C^-1 e) over
    k_3d = sqrt(3 F(0.95; 3, nu)) (chi-square 2.796 at infinite nu), so a correct
    covariance gives en <= 1 for 95 % of points. ``en_axes`` are the per-coordinate figures
    |e_i| / (t(0.975; nu_i) sqrt(C_ii)), nu_i = f_i (C_ii / C_measured,ii)^2 with f_i from
    ``dof_axes`` (k, 3) (default ``dof``). ``expanded_uncertainty`` is
    k_3d sqrt(e^T C e / |e|^2), the 95 % size along the error.  Each row states its
    ``coverage_factor`` (k_3d), ``coverage_factors_axes`` and ``dof`` (None = infinite).
    """
    k = len(points)
    f3 = np.broadcast_to(np.asarray(np.inf if dof is None else dof, float), (k,))
    fa = (np.broadcast_to(f3[:, None], (k, 3)) if dof_axes is None
          else np.broadcast_to(np.asarray(dof_axes, float), (k, 3)))
    out = []
    for r in refs:
        p, c = points[r.index], np.asarray(covariances[r.index], float)
        truth = np.asarray(r.coordinates, float) * scale
        e = p - truth
        norm = float(np.linalg.norm(e))
        cov = c + (r.uncertainty * scale) ** 2 * np.eye(3)
        if not np.all(np.isfinite(e)):
            out.append({"index": r.index, "id": ids[r.index] if ids else None, "error": None,
                        "error_norm": None, "expanded_uncertainty": None, "en": None,
                        "en_axes": None, "note": "point not solved"})
            continue
        fi = float(f3[r.index]) if np.isfinite(f3[r.index]) and f3[r.index] > 0 else None
        nu = effective_dof(cov, [(c, fi)])
        k3 = coverage_factor(PROBABILITY, 3, nu)
        ci, ti = np.diag(c), np.diag(cov)
        fai = np.asarray(fa[r.index], float)
        with np.errstate(divide="ignore", invalid="ignore"):
            nu_ax = np.where(np.isfinite(fai) & (fai > 0) & (ci > 0),
                             fai * (ti / np.where(ci > 0, ci, 1.0)) ** 2, np.inf)
        k_ax = coverage_factors(PROBABILITY, 1, nu_ax)
        maha = float(np.sqrt(e @ np.linalg.solve(cov, e)))
        u_dir = float(np.sqrt(e @ cov @ e / norm**2)) if norm > 0 else float(
            np.sqrt(np.trace(cov) / 3))
        out.append({"index": r.index, "id": ids[r.index] if ids else None,
                    "error": e.tolist(), "error_norm": norm,
                    "expanded_uncertainty": k3 * u_dir, "coverage_factor": k3,
                    "coverage_factors_axes": k_ax.tolist(),
                    "dof": nu if np.isfinite(nu) else None,
                    "coverage_probability": PROBABILITY,
                    "en": maha / k3,
                    "en_axes": (np.abs(e) / (k_ax * np.sqrt(ti))).tolist()})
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
