"""wMPS job runners: orientation calibration and weighted positioning."""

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
                   "reference_positions": "data.references[].position"}


def _angles(rows, to_rad: float) -> np.ndarray:
    """(k, t, 2) scan angles in rad, NaN = not seen."""
    return readings(rows, to_rad).reshape(len(rows), -1, 2)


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
    theta = _angles([r.angles for r in d.receivers], a)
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
    res = wmps.calibrate_orientation(transmitters, theta, d.sigma_angle * a, control=control,
                                     scale_bars=bars, transmitter_ids=ids, alpha=d.alpha)
    result = {**res.to_dict(), "transmitter_ids": ids,
              "receiver_ids": [r.id for r in d.receivers], "units": UNITS}
    if not result.get("converged", True):
        raise ConvergenceError(f"orientation calibration did not converge: "
                               f"{result.get('termination')}", field="data.receivers")
    calib = res.calibration.to_dict()
    covariance = np.asarray(calib.pop("covariance"), float)
    gt = result["global_test"]
    w = [np.abs(np.array(res_w, dtype=float)).ravel() for key, res_w in
         result["residuals"].items() if key.endswith("_w") and res_w is not None]
    w_all = np.concatenate(w) if w else np.array([np.nan])
    stats = {"max_standardised_residual": float(np.nanmax(w_all)) if np.isfinite(w_all).any()
             else None,
             "n_rejected": len(result["data_snooping"]["rejected"]),
             "global_test_passed": gt["passed"]}
    new = NewCalibration(
        kind="wmps.orientation", parameters=calib, parameter_names=calib["parameter_names"],
        covariance=covariance, datum={"type": calib.get("datum_type"),
                                      "description": calib.get("datum")},
        variance_factor=result["variance_factor"], dof=result["dof"], residual_stats=stats,
        solver={"name": "metrology.wmps.calibrate_orientation",
                "settings": {"alpha": d.alpha, "sigma_angle_rad": d.sigma_angle * a}})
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
                        else None, remove_outliers=True)
    ids = [r.id for r in d.receivers]
    result = {**res.to_dict(), "transmitter_ids": cal_ids, "receiver_ids": ids, "units": UNITS,
              "weighting": d.weighting,
              "references": ({**references.to_dict(), "ids": [r.id for r in d.references]}
                             if references is not None else None),
              "calibration_version": {"id": c["id"], "number": c["number"]}}
    if d.reference_points:
        result["reference_checks"] = reference_checks(res.positions, res.covariance,
                                                      d.reference_points, k, ids)
    ok = res.status == "ok"
    summary = {"points": int(ok.size), "points_ok": int(ok.sum()),
               "calibration_version": result["calibration_version"],
               "weighting": d.weighting,
               "max_geometry": float(np.nanmax(res.geometry[ok])) if ok.any() else None}
    return Outcome(result=result, summary=summary)


RUNNERS = {"wmps.orientation": run_orientation, "wmps.measure": run_measure}
