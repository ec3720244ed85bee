"""wMPS orientation calibration (``wmps.orientation``): transmitter poses from receiver scans
(bundle adjustment); creates a candidate calibration version.

Runner :func:`run_orientation`, checks :func:`orientation_checks`, figures :func:`figures`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from metrology import wmps
from metrology.errors import ConvergenceError, DataError
from service.kinds.base import JobContext, JobKind, Outcome
from service.kinds.wmps_common import new_calibration
from service.reports import checks as C
from service.reports import figures as F
from service.reports.checks.adjustment import (
    convergence_check,
    global_test_check,
    mc_check,
    parameter_sigma_check,
    reference_check,
    rejected_table,
    rejections_check,
    w_check,
)
from service.reports.checks.common import (
    arr,
    num,
    sigmas_from,
)
from service.reports.checks.geometry import geometry_check
from service.reports.checks.tables import (
    parameter_table,
    transmitters_table,
)
from service.usecases.runners.common import (
    UNITS,
    readings,
    wire_fields,
)

_ORIENT_FIELDS = {"theta": "data.receivers[].angles", "sigma": "data.sigma_angle",
                  "control": "data.receivers[].control_point", "scale_bars": "data.scale_bars",
                  "transmitters": "data.transmitters"}


def _receiver_observations(receivers, t: int, sigma_default: float, to_rad: float
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(theta (n, t, 2), sigma (n, t, 2), scans (n, t, 2)) in rad from single or repeated scans.

    A receiver with repeated scans contributes their circular mean per plane with sigma /
    sqrt(number of scans that saw the plane); ``sigma`` is the receiver's own per-plane
    sigma (one scan) where given, else the session's.
    """
    n = len(receivers)
    theta = np.full((n, t, 2), np.nan)
    sig = np.full((n, t, 2), sigma_default)
    count = np.ones((n, t, 2), int)
    for i, r in enumerate(receivers):
        if r.sigma is not None:
            own = readings(r.sigma, to_rad).reshape(t, 2)
            sig[i] = np.where(np.isfinite(own), own, sigma_default)
        if r.scans is None:
            theta[i] = readings(r.angles, to_rad).reshape(t, 2)
            continue
        sc = readings(r.scans, to_rad).reshape(len(r.scans), t, 2)
        ok = np.isfinite(sc)
        c = ok.sum(axis=0)
        s_ = np.where(ok, np.sin(np.nan_to_num(sc)), 0.0).sum(0)
        c_ = np.where(ok, np.cos(np.nan_to_num(sc)), 0.0).sum(0)
        theta[i] = np.where(c > 0, np.mod(np.arctan2(s_, c_), 2 * np.pi), np.nan)
        count[i] = np.maximum(c, 1)
    return theta, sig / np.sqrt(count), count


@wire_fields(_ORIENT_FIELDS)
def run_orientation(ctx: JobContext) -> Outcome:
    up = ctx.upload
    d, k, a = up.data, up.units.length_to_mm, up.units.angle_to_rad
    transmitters = []
    for i, t in enumerate(d.transmitters):
        if t.nominal_pose is None:
            raise DataError("orientation calibration needs a nominal pose (start value) for "
                            "every transmitter", field=f"data.transmitters[{i}].nominal_pose")
        planes = np.array(t.planes, float)
        planes[:, 3] *= k
        transmitters.append(wmps.Transmitter.from_pose(
            planes, np.array(t.nominal_pose.rotation_vector) * a,
            np.array(t.nominal_pose.translation) * k))
    theta, sig_obs, n_scans = _receiver_observations(d.receivers, len(d.transmitters),
                                                     d.sigma_angle * a, a)
    ctrl_idx = [i for i, r in enumerate(d.receivers) if r.control_point is not None]
    control = None
    if ctrl_idx:
        control = wmps.ControlPoints(
            receiver=np.array(ctrl_idx),
            xyz=np.array([d.receivers[i].control_point.coordinates for i in ctrl_idx]) * k,
            sigma=np.array([d.receivers[i].control_point.sigma for i in ctrl_idx]) * k)
    bars = None
    if d.scale_bars:
        index = {r.id: i for i, r in enumerate(d.receivers)}
        bars = wmps.ScaleBars(first=np.array([index[b.receiver_a] for b in d.scale_bars]),
                              second=np.array([index[b.receiver_b] for b in d.scale_bars]),
                              length=np.array([b.length for b in d.scale_bars]) * k,
                              sigma=np.array([b.sigma for b in d.scale_bars]) * k)
    ids = [t.id for t in d.transmitters]
    res = wmps.calibrate_orientation(transmitters, theta, sig_obs, control=control,
                                     scale_bars=bars, transmitter_ids=ids, alpha=d.alpha)
    result = {**res.to_dict(), "transmitter_ids": ids,
              "receiver_ids": [r.id for r in d.receivers], "units": UNITS}
    if not result.get("converged", True):
        raise ConvergenceError(f"orientation calibration did not converge: "
                               f"{result.get('termination')}", field="data.receivers")
    result["observations"] = {
        "sigma": sig_obs.tolist(), "n_scans": n_scans.tolist(),
        "note": "per receiver, transmitter and plane: the sigma (rad) of the observation "
                "used (one scan's sigma / sqrt(n_scans) for repeated scans) and n_scans"}
    gt = result["global_test"]
    w = [np.abs(np.array(res_w, dtype=float)).ravel() for key, res_w in
         result["residuals"].items() if key.endswith("_w") and res_w is not None]
    w_all = np.concatenate(w) if w else np.array([np.nan])
    stats = {"max_standardised_residual": float(np.nanmax(w_all)) if np.isfinite(w_all).any()
             else None,
             "n_rejected": len(result["data_snooping"]["rejected"]),
             "global_test_passed": gt["passed"]}
    new = new_calibration(
        "wmps.orientation", res.calibration, residual_stats=stats,
        solver={"name": "metrology.wmps.calibrate_orientation",
                "settings": {"alpha": d.alpha, "sigma_angle_rad": d.sigma_angle * a,
                             "per_observation_sigma": any(r.sigma is not None
                                                          for r in d.receivers),
                             "repeated_scans": any(r.scans is not None
                                                   for r in d.receivers)}})
    summary = {"converged": True, "variance_factor": result["variance_factor"],
               "dof": result["dof"], **stats, "iterations": result.get("iterations")}
    return Outcome(result=result, summary=summary, calibration=new)


def orientation_checks(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
                      ) -> tuple[list, list, dict, list]:
    tables: list[dict] = []
    checks = [convergence_check(result)]
    gt = result.get("global_test") or {}
    checks.append(global_test_check(result.get("variance_factor", gt.get("variance_factor")),
                                    result.get("dof", gt.get("dof")), tol["global_test_alpha"],
                                    gt, plots=["histogram"]))
    checks.append(w_check(result, tol))
    checks.append(rejections_check(result, tol, n_obs=result.get("n_observations")))
    if result.get("rejected"):
        tables.append(rejected_table(result))
    cal = result.get("calibration") or result
    names = list(cal.get("parameter_names") or result.get("parameter_names") or [])
    cov = arr(cal.get("covariance", result.get("covariance")), 2)
    sig = sigmas_from({"covariance": cov, "parameter_sigmas": result.get("parameter_sigmas")})
    rot = [k for k, n in enumerate(names) if ".rot_" in n]
    extra = {"max_rotation_sigma_urad": float(1e6 * np.nanmax(sig[rot])) if sig is not None
             and rot and sig.size == len(names) else None}
    checks.append(parameter_sigma_check(names, sig, tol["max_parameter_sigma"],
                                         label="transmitter translation",
                                         selector=lambda n: ".T_" in n, extra=extra))
    g = arr(result.get("geometry"), 1)
    checks.append(geometry_check(g, tol["max_pdop"], what="geometry figure",
                                  title="Geometry figure over the receivers",
                                  missing="the orientation result carries no per-receiver "
                                  "geometry figure"))
    checks.append(mc_check(result, tol, names))
    c, t = reference_check(result.get("reference_checks") or result.get("control_checks"), tol,
                           "no independent reference points in the session (control points "
                           "enter the adjustment and are judged by its residuals)")
    checks.append(c)
    if t:
        tables.append(t)
    ids = list(cal.get("transmitter_ids") or result.get("transmitter_ids") or [])
    trs = cal.get("transmitters") or result.get("transmitters") or []
    tables.insert(0, transmitters_table(trs, ids, cov,
                                        "Transmitter poses (centre in the global frame)",
                                        "centre = −Rᵀ T; σ from the pose covariance."))
    tables.insert(1, parameter_table(names, arr(result.get("parameters"), 1), sig,
                                      result.get("monte_carlo"), title="Pose parameters",
                                      unit_of=lambda n: "rad" if ".rot_" in n else "mm"))
    summary = {"n_transmitters": len(trs), "n_receivers": result.get("n_receivers"),
               "n_observations": result.get("n_observations"),
               "variance_factor": num(result.get("variance_factor")),
               "dof": result.get("dof"), "iterations": result.get("iterations"),
               "datum": cal.get("datum") if isinstance(cal.get("datum"), str)
               else (cal.get("datum") or {}).get("description")}
    return checks, tables, summary, []


def _wmps_orientation_figs(result: Mapping[str, Any], tol: Mapping[str, Any],
                           notes: list[str]) -> list[F.Figure | None]:
    from service.reports import plots as P

    figs: list[F.Figure | None] = []
    cal = result.get("calibration") or result
    trs = cal.get("transmitters") or []
    ids = list(cal.get("transmitter_ids") or [f"T{i + 1}" for i in range(len(trs))])
    cen = F._centres(trs)
    rec = C.arr(result.get("receiver_positions", result.get("points")), 2)
    geom = C.arr(result.get("geometry"), 1)
    if cen is not None:
        k = 0 if rec is None else rec.shape[0]
        sel = P.subsample(k)
        figs.append(F._fig("layout", "Layout: transmitters and receivers",
                           "Transmitter head centres (triangles) and receiver positions"
                           + (" coloured by the geometry figure" if geom is not None else "")
                           + "; global frame, mm.",
                           lambda: P.plot_layout(cen, ids, rec[sel] if rec is not None else None,
                                                 geom[sel] if geom is not None and geom.size == k
                                                 else None, station_label="transmitter",
                                                 point_label="receivers",
                                                 value_label="geometry figure"), notes,
                           shown=len(sel) if k else None, total=k or None))
    figs += F._angle_residual_figs(result, ids, notes)
    names = list(cal.get("parameter_names") or result.get("parameter_names") or [])
    cov = C.arr(cal.get("covariance", result.get("covariance")), 2)
    sig = C.sigmas_from({"covariance": cov, "parameter_sigmas": result.get("parameter_sigmas")})
    figs += F._common_param_figs(names, sig, cov, tol, result.get("monte_carlo"), notes,
                                 select=lambda n: ".T_" in n, what="transmitter translation")
    if result.get("convergence"):
        figs.append(F._fig("convergence", "Convergence", "Bundle adjustment cost and step size "
                           "per iteration.", lambda: P.plot_convergence(result["convergence"]),
                           notes))
    if geom is not None:
        figs.append(F._fig("geometry", "Geometry figure at the receivers",
                           "PDOP analogue of each receiver (dimensionless); dashed: tolerance.",
                           lambda: P.plot_geometry(geom, limit=tol["max_pdop"],
                                                   label="geometry figure",
                                                   point_label="receiver",
                                                   title="Geometry figure at the receivers"),
                           notes))
    return figs


def figures(result: Mapping[str, Any], tol: Mapping[str, Any], context: Mapping[str, Any],
            notes: list[str]) -> list[F.Figure | None]:
    return _wmps_orientation_figs(result, tol, notes)


KIND = JobKind(name="wmps.orientation", family="wmps", title="wMPS orientation calibration",
               run=run_orientation, checks=orientation_checks, figures=figures,
               creates_version=True)
