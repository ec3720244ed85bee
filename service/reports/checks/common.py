"""Building blocks of every QA check: check records, the verdict, tolerances, number helpers.

* :func:`check` / :func:`not_applicable` / :func:`compare` build one check dict
  (:class:`schemas.reports.Check`); :func:`verdict` sums a list of them up.
* :func:`resolve_tolerances` fills a network's tolerances with the defaults.
* :func:`arr`, :func:`num`, :func:`jsonable`, :func:`fmt`: tolerant conversion of stored
  (nested-list, possibly missing) values and their display form.
* :func:`sigmas_from`, :func:`correlation`, :func:`station_index`: reading parameter vectors.
* Report-wide constants: :data:`CHECK_ORDER`, :data:`TITLES`, :data:`MAX_TABLE_ROWS`
  (the titles of job kinds are the kinds' own: :mod:`service.kinds`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from schemas.networks import Tolerances

#: Rows of point tables (worst points) shown in a report; the result holds all of them.
MAX_TABLE_ROWS = 20

CHECK_ORDER = ("convergence", "global_test", "max_standardised_residual", "outlier_rejections",
               "parameter_sigmas", "geometry", "monte_carlo", "reference_points")

TITLES = {
    "calibration_version": "Calibration version used",
    "points_solved": "Points solved",
    "convergence": "Convergence",
    "global_test": "Global test of the variance factor",
    "max_standardised_residual": "Largest standardised residual |w|",
    "outlier_rejections": "Data-snooping rejections",
    "outlier_flags": "Points flagged as outliers",
    "parameter_sigmas": "Parameter standard deviations",
    "geometry": "Geometry (PDOP) over the measured points",
    "monte_carlo": "Linearised vs Monte Carlo uncertainty",
    "reference_points": "Errors at reference points (E_n)",
    "drift": "Drift since the previous version",
}

def arr(x: Any, dims: int | None = None) -> np.ndarray | None:
    """Nested lists (None = missing) -> float array with NaN; None stays None."""
    if x is None:
        return None
    try:
        a = np.array(x, dtype=float)
    except (TypeError, ValueError):
        return None
    if dims is not None and a.ndim != dims:
        return None
    return a


def num(x: Any) -> float | None:
    """A finite float, or None."""
    if x is None or isinstance(x, bool):
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def jsonable(x: Any) -> Any:
    """numpy scalars / arrays -> Python; NaN / inf -> None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.bool_ | bool):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return num(x)
    return x


def resolve_tolerances(raw: Mapping[str, Any] | None) -> tuple[dict[str, Any], list[str]]:
    """The network's tolerances with defaults filled in, plus notes on anything ignored."""
    notes: list[str] = []
    raw = dict(raw or {})
    known = {k: v for k, v in raw.items() if k in Tolerances.model_fields}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        notes.append(f"unknown tolerance keys ignored: {', '.join(unknown)}")
    try:
        tol = Tolerances.model_validate(known).model_dump()
    except ValueError as exc:
        notes.append(f"network tolerances invalid ({exc.__class__.__name__}); defaults used")
        tol = Tolerances().model_dump()
    return tol, notes


def check(cid: str, status: str, *, value: Any = None, unit: str | None = None,
          comparison: str = "none", threshold: float | None = None, lower: float | None = None,
          upper: float | None = None, reason: str | None = None,
          details: Mapping[str, Any] | None = None, plots: Sequence[str] = (),
          title: str | None = None) -> dict[str, Any]:
    """One check dict (see :class:`schemas.reports.Check`)."""
    return {"id": cid, "title": title or TITLES.get(cid, cid), "status": status,
            "value": jsonable(value), "unit": unit, "comparison": comparison,
            "threshold": num(threshold), "lower": num(lower), "upper": num(upper),
            "reason": reason, "details": jsonable(dict(details or {})), "plots": list(plots)}


def not_applicable(cid: str, reason: str, **kw: Any) -> dict[str, Any]:
    return check(cid, "not_applicable", reason=reason, **kw)


def compare(cid: str, value: float | None, threshold: float | None, *, op: str = "<=",
            unit: str | None = None, what: str = "", fail_status: str = "fail",
            **kw: Any) -> dict[str, Any]:
    """``value op threshold`` -> pass / fail (or ``fail_status``); n/a if value is missing."""
    if value is None or threshold is None:
        return not_applicable(cid, kw.pop("missing_reason", None) or
                              f"{what or 'the figure'} could not be computed",
                              unit=unit, comparison=op, threshold=threshold, **kw)
    ok = value <= threshold if op == "<=" else value >= threshold
    status = "pass" if ok else fail_status
    reason = kw.pop("reason", None)
    if reason is None and not ok:
        reason = f"{what or 'value'} {fmt(value)} {'exceeds' if op == '<=' else 'is below'} " \
                 f"the threshold {fmt(threshold)}{' ' + unit if unit else ''}"
    kw.pop("missing_reason", None)
    return check(cid, status, value=value, unit=unit, comparison=op, threshold=threshold,
                 reason=reason, **kw)


def fmt(v: Any, unit: str | None = None, digits: int = 4) -> str:
    """The display form of a figure (shared with the HTML template).

    Lengths in mm of 1 mm or more keep 4 decimals (0.1 µm), so coordinates are not rounded
    away; everything else shows ``digits`` significant digits.
    """
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        if v == 0:
            return "0"
        if unit == "mm" and 1 <= abs(v) < 1e7:
            return f"{v:.4f}"
        if 1e-3 <= abs(v) < 1e6:
            return f"{v:.{digits}g}"
        return f"{v:.{digits - 1}e}"
    return str(v)


def verdict(checks: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    counts = {s: 0 for s in ("pass", "fail", "warn", "not_applicable")}
    for c in checks:
        counts[c["status"]] += 1
    failed = [c["id"] for c in checks if c["status"] == "fail"]
    warned = [c["id"] for c in checks if c["status"] == "warn"]
    na = [c["id"] for c in checks if c["status"] == "not_applicable"]
    status = "fail" if failed else "pass"
    text = (f"FAIL: {len(failed)} check(s) failed ({', '.join(failed)})" if failed else
            f"PASS: all {counts['pass']} evaluated checks passed")
    if warned:
        text += f"; {len(warned)} warning(s)"
    if na:
        text += f"; {len(na)} not applicable"
    return {"status": status, "text": text, "counts": counts, "failed": failed,
            "warnings": warned, "not_applicable": na}


def station_index(name: str) -> tuple[int, int] | None:
    """'y3' -> (station 3, coordinate 1); 'x0' (home) -> (0, 0); other names -> None."""
    if len(name) >= 2 and name[0] in "xyz" and name[1:].isdigit():
        return int(name[1:]), "xyz".index(name[0])
    return None


def sigmas_from(result: Mapping[str, Any]) -> np.ndarray | None:
    s = arr(result.get("parameter_sigmas"), 1)
    if s is None:
        cov = arr(result.get("covariance"), 2)
        if cov is not None and cov.shape[0] == cov.shape[1]:
            s = np.sqrt(np.clip(np.diag(cov), 0, None))
    return s


def correlation(cov: np.ndarray) -> np.ndarray:
    d = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = cov / d[:, None] / d[None, :]
    return np.clip(c, -1, 1)

