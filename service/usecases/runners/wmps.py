"""wMPS job runners: orientation calibration, import of known poses, weighted positioning.

Every calibration version of a wMPS network -- computed by ``wmps.orientation`` or
registered by ``wmps.import`` -- leaves here as one :class:`NewCalibration` built by
:func:`_new_calibration`, so both go through the same registry path and review.
"""

from __future__ import annotations

import numpy as np

from metrology import wmps
from metrology.errors import ConvergenceError, DataError
from service.registry.versions import NewCalibration
from service.usecases.compute import JobContext, Outcome
from service.usecases.runners.common import readings, reference_checks, wire_fields

UNITS = {"length": "mm", "angle": "rad"}
_ORIENT_FIELDS = {"theta": "data.receivers[].angles", "sigma": "data.sigma_angle",
                  "control": "data.receivers[].control_point", "scale_bars": "data.scale_bars",
                  "transmitters": "data.transmitters"}
_MEASURE_FIELDS = {"theta": "data.receivers[].angles", "sigma": "data.sigma_angle",
                   "references": "data.references", "reference_scans": "data.references",
                   "reference_positions": "data.references[].position",
                   "sigma_growth_per_m": "data.sigma_growth_per_m"}
_IMPORT_FIELDS = {"covariance": "data.covariance", "transmitters": "data.transmitters"}


def _angles(rows, to_rad: float) -> np.ndarray:
    """(k, t, 2) scan angles in rad, NaN = not seen."""
    return readings(rows, to_rad).reshape(len(rows), -1, 2)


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


def _new_calibration(kind: str, calib: wmps.WmpsCalibration, *, residual_stats: dict,
                     solver: dict) -> NewCalibration:
    """The one registry hand-over of a wMPS calibration (orientation or import)."""
    params = calib.to_dict()
    covariance = np.asarray(params.pop("covariance"), float)
    vf = params.get("variance_factor")
    return NewCalibration(
        kind=kind, parameters=params, parameter_names=params["parameter_names"],
        covariance=covariance, datum={"type": params.get("datum_type"),
                                      "description": params.get("datum")},
        variance_factor=vf, dof=params.get("dof"), residual_stats=residual_stats,
        solver=solver)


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
    new = _new_calibration(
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


_METHODS = {"dynamic-nearest": ("angle-dynamic", "nearest"),
            "dynamic-idw": ("angle-dynamic", "idw"),
            "unweighted": ("angle", "nearest"), "linear": ("linear", "nearest")}


@wire_fields(_MEASURE_FIELDS)
def run_measure(ctx: JobContext) -> Outcome:
    up = ctx.upload
    d, k, a = up.data, up.units.length_to_mm, up.units.angle_to_rad
    c = ctx.calibration
    calib = wmps.WmpsCalibration.from_dict({**c["parameters"], "covariance": c["covariance"]})
    cal_ids = list(calib.transmitter_ids)
    unknown = [t for t in d.transmitter_ids if t not in cal_ids]
    if unknown:
        raise DataError(f"transmitters {unknown} are not in calibration version {c['number']}",
                        field="data.transmitter_ids")
    order = [d.transmitter_ids.index(t) if t in d.transmitter_ids else None for t in cal_ids]

    def reorder(theta: np.ndarray) -> np.ndarray:  # wire column order -> calibration order
        out = np.full((*theta.shape[:-2], len(cal_ids), 2), np.nan)
        for j, src in enumerate(order):
            if src is not None:
                out[..., j, :] = theta[..., src, :]
        return out

    theta = reorder(_angles([r.angles for r in d.receivers], a))
    references = None
    if d.references:
        s_max = max(len(r.scans) for r in d.references)
        scans = np.full((len(d.references), s_max, len(d.transmitter_ids), 2), np.nan)
        for i, r in enumerate(d.references):
            scans[i, :len(r.scans)] = readings(r.scans, a)
        positions = None
        if d.references[0].position is not None:
            positions = np.array([r.position for r in d.references]) * k
        references = wmps.ReferenceField.from_scans(reorder(scans), positions,
                                                    transmitters=calib)
    method, rule = _METHODS[d.weighting]
    sigma = d.sigma_angle * a if d.sigma_angle is not None else None
    res = wmps.position(calib, theta, method=method, weight_rule=rule, sigma=sigma,
                        references=references if method == "angle-dynamic" or sigma is None
                        else None, remove_outliers=d.reject_planes, alpha=d.alpha,
                        sigma_growth_per_m=d.sigma_growth_per_m)
    ids = [r.id for r in d.receivers]
    result = {**res.to_dict(), "transmitter_ids": cal_ids, "receiver_ids": ids, "units": UNITS,
              "weighting": d.weighting,
              "references": ({**references.to_dict(), "ids": [r.id for r in d.references]}
                             if references is not None else None),
              "calibration_version": {"id": c["id"], "number": c["number"]}}
    if d.reference_points:
        result["reference_checks"] = reference_checks(res.positions, res.covariance,
                                                      d.reference_points, k, ids,
                                                      dof=res.coverage_dof)
    ok = res.status == "ok"
    summary = {"points": int(ok.size), "points_ok": int(ok.sum()),
               "calibration_version": result["calibration_version"],
               "weighting": d.weighting, "reject_planes": d.reject_planes,
               "n_planes_rejected": int(res.rejected.sum()),
               "max_geometry": float(np.nanmax(res.geometry[ok])) if ok.any() else None}
    return Outcome(result=result, summary=summary)


def _rotation(pose, to_rad: float) -> np.ndarray:
    if pose.rotation_vector is not None:
        return wmps.rotation_from_vector(np.array(pose.rotation_vector, float) * to_rad)
    R = np.array(pose.rotation_matrix, float)
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0):
        raise DataError("rotation_matrix is not a proper rotation (R R^T = I, det R = +1 to "
                        "1e-9)", field="transmitters")
    return R


@wire_fields(_IMPORT_FIELDS)
def run_import(ctx: JobContext) -> Outcome:
    """Register known transmitter poses (a vendor calibration) as a candidate version."""
    up = ctx.upload
    d, k, a = up.data, up.units.length_to_mm, up.units.angle_to_rad
    t = len(d.transmitters)
    transmitters = []
    for tr in d.transmitters:
        planes = np.array(tr.planes, float)
        planes[:, 3] *= k
        transmitters.append(wmps.Transmitter(planes, _rotation(tr.pose, a),
                                             np.array(tr.pose.translation, float) * k))
    unit = np.tile(np.r_[np.full(3, a), np.full(3, k)], t)  # wire units -> rad, mm
    given = d.covariance is not None or any(tr.covariance is not None
                                            for tr in d.transmitters)
    C = np.zeros((6 * t, 6 * t))
    if d.covariance is not None:
        C = np.array(d.covariance, float)
    else:
        for i, tr in enumerate(d.transmitters):
            if tr.covariance is not None:
                C[6 * i:6 * i + 6, 6 * i:6 * i + 6] = np.array(tr.covariance, float)
    C = C * np.outer(unit, unit)
    if not np.allclose(C, C.T, rtol=1e-9, atol=0.0):
        raise DataError("covariance is not symmetric", field="covariance")
    ev = np.linalg.eigvalsh(0.5 * (C + C.T)) if given else np.zeros(1)
    if ev.min() < -1e-9 * max(ev.max(), 1e-300):
        raise DataError(f"covariance is not positive semi-definite (smallest eigenvalue "
                        f"{ev.min():.3e})", field="covariance")
    ids = [tr.id for tr in d.transmitters]
    source = d.source.model_dump()
    missing = [tr.id for tr in d.transmitters if d.covariance is None and tr.covariance is None]
    calib = wmps.WmpsCalibration(
        transmitters=tuple(transmitters), covariance=0.5 * (C + C.T),
        parameter_names=wmps.pose_parameter_names(ids),
        datum=f"{d.datum} (imported: {d.source.vendor}, certificate {d.source.certificate_id})",
        datum_type="imported", variance_factor=float("nan"), dof=0, transmitter_ids=tuple(ids),
        meta={"source": source, "covariance_given": given,
              "transmitters_without_covariance": missing,
              "covariance_dof": d.covariance_dof})
    notes = []
    if missing:
        notes.append(f"no covariance for {', '.join(missing)}: measurements with this version "
                     f"carry no calibration uncertainty from them")
    result = {"kind": "wmps_import", "calibration": calib.to_dict(), "transmitter_ids": ids,
              "parameter_sigmas": calib.sigmas.tolist(), "source": source,
              "covariance_given": given, "covariance_dof": d.covariance_dof,
              "transmitters_without_covariance": missing, "notes": notes, "units": UNITS}
    new = _new_calibration("wmps.import", calib,
                           residual_stats={"imported": True, "covariance_given": given},
                           solver={"name": "lvmcal.wmps.import",
                                   "settings": {"source": source,
                                                "covariance_dof": d.covariance_dof}})
    summary = {"n_transmitters": t, "covariance_given": given,
               "source_vendor": d.source.vendor, "source_certificate_id": d.source.certificate_id}
    return Outcome(result=result, summary=summary, calibration=new)


RUNNERS = {"wmps.orientation": run_orientation, "wmps.measure": run_measure,
           "wmps.import": run_import}
