"""wMPS import of known transmitter poses (``wmps.import``): a vendor calibration registered
as a candidate calibration version (nothing is adjusted).

Runner :func:`run_import`, checks :func:`import_checks`, figures :func:`figures` (none of
its own).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from metrology import wmps
from metrology.errors import DataError
from service.kinds.base import JobContext, JobKind, Outcome
from service.kinds.wmps_common import new_calibration
from service.reports import figures as F
from service.reports.checks.adjustment import (
    parameter_sigma_check,
)
from service.reports.checks.common import (
    arr,
    check,
    not_applicable,
    sigmas_from,
)
from service.reports.checks.tables import (
    parameter_table,
    transmitters_table,
)
from service.usecases.runners.common import (
    UNITS,
    wire_fields,
)

_IMPORT_FIELDS = {"covariance": "data.covariance", "transmitters": "data.transmitters"}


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
    new = new_calibration("wmps.import", calib,
                           residual_stats={"imported": True, "covariance_given": given},
                           solver={"name": "lvmcal.wmps.import",
                                   "settings": {"source": source,
                                                "covariance_dof": d.covariance_dof}})
    summary = {"n_transmitters": t, "covariance_given": given,
               "source_vendor": d.source.vendor, "source_certificate_id": d.source.certificate_id}
    return Outcome(result=result, summary=summary, calibration=new)


def import_checks(result: Mapping[str, Any], tol: Mapping[str, Any], ctx: Mapping[str, Any]
                  ) -> tuple[list, list, dict, list]:
    """Imported transmitter poses (``wmps.import``): nothing is adjusted here, so only the
    stated uncertainties can be judged; the review of the version decides the rest."""
    cal = result.get("calibration") or {}
    src = result.get("source") or {}
    why = (f"poses imported from {src.get('vendor', '?')} (certificate "
           f"{src.get('certificate_id', '?')}); nothing is adjusted")
    checks = [not_applicable("convergence", why),
              not_applicable("global_test", f"{why}: no residuals"),
              not_applicable("max_standardised_residual", f"{why}: no residuals"),
              not_applicable("outlier_rejections", f"{why}: no observations")]
    names = list(cal.get("parameter_names") or [])
    cov = arr(cal.get("covariance"), 2)
    sig = sigmas_from({"covariance": cov, "parameter_sigmas": result.get("parameter_sigmas")})
    missing = list(result.get("transmitters_without_covariance") or [])
    if not result.get("covariance_given"):
        checks.append(check("parameter_sigmas", "warn", value=None, comparison="<=",
                            threshold=tol["max_parameter_sigma"], unit="mm",
                            reason="no covariance was imported: measurements with this "
                            "version carry no calibration uncertainty"))
    else:
        checks.append(parameter_sigma_check(names, sig, tol["max_parameter_sigma"],
                                             label="transmitter translation",
                                             selector=lambda n: ".T_" in n))
        if missing:
            checks[-1]["status"] = "warn" if checks[-1]["status"] == "pass" else \
                checks[-1]["status"]
            checks[-1]["reason"] = (f"no covariance for {', '.join(missing)}: "
                                    "their calibration uncertainty is not carried")
    checks.append(not_applicable("geometry", f"{why}: no receivers"))
    checks.append(not_applicable("monte_carlo", why))
    checks.append(not_applicable("reference_points", "an import has no reference points; "
                                 "check the version with a wmps.measure session"))
    ids = list(cal.get("transmitter_ids") or result.get("transmitter_ids") or [])
    trs = cal.get("transmitters") or []
    tables = [transmitters_table(trs, ids, cov, "Imported transmitter poses (centre in the "
                                 "global frame)", "centre = −Rᵀ T; σ from the imported "
                                 "covariance."),
              parameter_table(names, arr(result.get("parameters"), 1), sig, None,
                              title="Pose parameters",
                              unit_of=lambda n: "rad" if ".rot_" in n else "mm")]
    summary = {"n_transmitters": len(trs), "source_vendor": src.get("vendor"),
               "source_certificate_id": src.get("certificate_id"),
               "covariance_given": result.get("covariance_given"),
               "covariance_dof": result.get("covariance_dof"),
               "datum": cal.get("datum")}
    return checks, tables, summary, list(result.get("notes") or [])


def figures(result: Mapping[str, Any], tol: Mapping[str, Any], context: Mapping[str, Any],
            notes: list[str]) -> list[F.Figure | None]:
    """No figures of its own (the reference figure, if any, is added by the caller)."""
    return []


KIND = JobKind(name="wmps.import", family="wmps",
               title="wMPS import of known transmitter poses", run=run_import,
               checks=import_checks, figures=figures, creates_version=True)
