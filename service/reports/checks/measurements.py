"""Checks and tables shared by point measurements of either system (multilateration, wMPS).

Per-point status (solved, converged), the calibration version used and its parameter sigmas,
the worst-points table and the u_3D summary.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from service.reports.checks.adjustment import parameter_sigma_check
from service.reports.checks.common import (
    MAX_TABLE_ROWS,
    arr,
    check,
    not_applicable,
    num,
    station_index,
)


def status_labels(result: Mapping[str, Any]) -> list[str] | None:
    """Per-point status as text: codes mapped through ``messages`` when the engine gives
    integer codes (multilateration), strings kept (wMPS)."""
    status = result.get("status")
    if not isinstance(status, list):
        return None
    msgs = result.get("messages") or {}
    return [str(msgs.get(str(x), x)) if not isinstance(x, str) else x for x in status]


def points_solved_check(status: Sequence[Any] | None, ok: Sequence[Any] | None) -> dict[str, Any]:
    if ok is None and status is None:
        return not_applicable("points_solved", "the result has no per-point status")
    if ok is None:
        ok = [s == "ok" for s in status]  # type: ignore[union-attr]
    okv = np.asarray(ok, bool)
    n, n_ok = int(okv.size), int(okv.sum())
    counts: dict[str, Any] = {"n_points": n, "n_ok": n_ok}
    if status is not None:
        vals, cnt = np.unique(np.asarray(status, dtype=str), return_counts=True)
        counts.update({f"status: {v}": int(c) for v, c in zip(vals, cnt, strict=True)})
    frac = n_ok / n if n else 0.0
    if n_ok == n:
        st, reason = "pass", None
    elif n_ok == 0:
        st, reason = "fail", "no point could be solved"
    else:
        st, reason = "warn", f"{n - n_ok} of {n} points have no position (see status counts)"
    return check("points_solved", st, value=frac, comparison=">=", threshold=1.0,
                 reason=reason, details=counts, unit="fraction")


def status_convergence_check(status: Sequence[Any] | None) -> dict[str, Any]:
    if status is None:
        return not_applicable("convergence", "the result has no per-point status")
    st = np.char.replace(np.asarray(status, dtype=str), " ", "_")
    bad = int(np.sum(np.char.startswith(st, "no_convergence")))
    return check("convergence", "pass" if bad == 0 else "warn", value=bad == 0,
                 comparison="is_true", details={"n_not_converged": bad, "n_points": int(st.size)},
                 reason=None if bad == 0 else f"{bad} point(s) did not converge (no position "
                 "reported for them)")


def calibration_used_check(cal: Mapping[str, Any] | None) -> dict[str, Any]:
    if not cal:
        return not_applicable("calibration_version", "the job names no calibration version")
    st = cal.get("status")
    details = {"number": cal.get("number"), "id": cal.get("id"), "status": st}
    if st in ("active", "approved", "superseded"):
        return check("calibration_version", "pass", value=st, details=details)
    if st == "rejected":
        return check("calibration_version", "fail", value=st, details=details,
                     reason="measured with a calibration version that review rejected")
    if st is None:
        return not_applicable("calibration_version", "the status of the version used is not "
                              "known to the report", details=details)
    return check("calibration_version", "warn", value=st, details=details,
                 reason=f"measured with a {st} version (not approved)")


def calibration_sigma_check(cal: Mapping[str, Any] | None, tol: Mapping[str, Any],
                             wmps: bool) -> dict[str, Any]:
    """Parameter sigmas of the calibration version a measurement used."""
    limit = tol["max_parameter_sigma"]
    if not cal or cal.get("covariance") is None:
        return not_applicable("parameter_sigmas", "a measurement estimates no system "
                              "parameters and the covariance of the version used is not "
                              "available to the report", unit="mm", comparison="<=",
                              threshold=limit)
    cov = arr(cal["covariance"], 2)
    names = list(cal.get("parameter_names") or [])
    sig = None if cov is None else np.sqrt(np.clip(np.diag(cov), 0, None))
    sel = ((lambda n: n.split(".")[-1].startswith("T_")) if wmps
           else (lambda n: (station_index(n) or (0, 0))[0] > 0))
    return parameter_sigma_check(
        names, sig, limit, selector=sel, plots=(),
        label="transmitter translation" if wmps else "station coordinate",
        source=f"calibration version {cal.get('number')}")


def worst_points_table(result: Mapping[str, Any], geom: np.ndarray | None, ok: np.ndarray,
                  label: str) -> dict[str, Any] | None:
    pts = arr(result.get("points", result.get("positions")), 2)
    cov = arr(result.get("covariance"), 3)
    if pts is None:
        return None
    k = pts.shape[0]
    r95 = arr(result.get("radius_95"), 1)
    if r95 is not None and r95.size != k:
        r95 = None
    ids = result.get("point_ids") or result.get("receiver_ids") or [None] * k
    order = np.arange(k)
    if geom is not None and geom.size == k:
        g = np.where(ok & np.isfinite(geom), geom, -np.inf)
        order = np.argsort(-g, kind="stable")
    sel = [int(i) for i in order if ok[i]][:MAX_TABLE_ROWS]
    rows = []
    for i in sel:
        s3 = (math.sqrt(max(float(np.trace(cov[i])), 0.0))
              if cov is not None and cov.shape[0] == k and np.isfinite(cov[i]).all() else None)
        rows.append({"point": ids[i] if ids[i] is not None else f"#{i}", "index": i,
                     "x": num(pts[i, 0]), "y": num(pts[i, 1]), "z": num(pts[i, 2]),
                     "u3d": s3, "geometry": num(geom[i]) if geom is not None and geom.size == k
                     else None, **({"radius_95": num(r95[i])} if r95 is not None else {})})
    return {"id": "worst_points", "title": f"Points with the largest {label}",
            "columns": [{"key": "point", "label": "Point"}, {"key": "index", "label": "Row"},
                        *({"key": ax, "label": ax, "unit": "mm"} for ax in "xyz"),
                        {"key": "u3d", "label": "u_3D = √tr C", "unit": "mm"},
                        *([{"key": "radius_95", "label": "95 % ellipsoid, largest semi-axis",
                            "unit": "mm"}] if r95 is not None else []),
                        {"key": "geometry", "label": label}],
            "rows": rows, "total_rows": int(ok.sum()),
            "note": f"{len(rows)} of {int(ok.sum())} solved points, largest {label} first; "
                    "all points are in the job result."
                    + (" 95 % ellipsoid: k^2 = 3 F(0.95; 3, dof), dof of the point's "
                       "covariance (Welch-Satterthwaite: length noise a-priori, calibration "
                       "with its dof)." if r95 is not None else "")}


def u3d_summary(cov: np.ndarray | None, ok: np.ndarray, radius_95: np.ndarray | None = None
                ) -> dict[str, Any]:
    """Median / max u_3D = sqrt(tr C) of the solved points; with ``radius_95`` (k,) also the
    largest 95 % ellipsoid semi-axis (``max_radius_95``)."""
    if cov is None or cov.shape[0] != ok.size or not ok.any():
        return {}
    u = np.sqrt(np.clip(np.trace(cov[ok], axis1=1, axis2=2), 0, None))
    out = {"median_u3d": num(np.nanmedian(u)), "max_u3d": num(np.nanmax(u))}
    if radius_95 is not None and radius_95.shape == ok.shape:
        out["max_radius_95"] = num(np.nanmax(radius_95[ok]))
    return out

