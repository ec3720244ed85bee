"""Replaying calibration history: recompute every version from its verbatim input session.

For an auditor: each calibration version names the session it was computed from and that
session's SHA-256. Replay checks the stored bytes still hash to it, re-runs the same solver
on them, and compares parameters and covariance with what the version holds. Runs where it
is called (CLI / worker), never in an HTTP request.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import undefer

from service.db.engine import unit_of_work
from service.db.models import CalibrationVersion, MeasurementSession
from service.kinds.registry import get_kind
from service.registry.arrays import pack
from service.registry.versions import load_covariance
from service.usecases.compute import load_context


@dataclass(frozen=True)
class ReplayResult:
    network_id: str
    number: int
    status: str
    inputs_intact: bool  # stored bytes hash to the SHA-256 the version names
    reproduced: bool  # parameters and covariance agree within the tolerances
    identical: bool  # the recomputed parameters and covariance are the same bytes
    max_parameter_difference: float | None  # mm (rad for wMPS rotations)
    max_covariance_difference: float | None  # relative to the largest variance
    software_then: str | None
    message: str
    # the QA verdict recomputed with the recorded tolerances equals the recorded one
    # (None: the version has no recorded verdict)
    verdict_reproduced: bool | None = None


def replay_version(version_id: str, *, tol_parameter: float = 1e-7,
                   tol_covariance: float = 1e-6) -> ReplayResult:
    """Recompute one version from its input session and compare."""
    with unit_of_work() as db:
        v = db.execute(select(CalibrationVersion).options(undefer(CalibrationVersion.covariance))
                       .where(CalibrationVersion.id == version_id)).scalar_one()
        stored_cov = load_covariance(v)
        stored = dict(zip(v.parameter_names, _parameter_vector(v.parameters), strict=False))
        stored_bytes = (v.parameters, v.covariance_sha256, v.variance_factor, v.dof)
        intact = True
        for ref in v.inputs:
            sess = db.execute(select(MeasurementSession).options(undefer(MeasurementSession.raw))
                              .where(MeasurementSession.id == ref["session_id"])).scalar_one()
            intact &= hashlib.sha256(sess.raw).hexdigest() == ref["sha256"] == sess.sha256
        head = {"network_id": v.network_id, "number": v.number, "status": v.status,
                "software_then": (v.solver or {}).get("version")}
        job_id = v.job_id
        verdict_then, qa_then = v.qa_verdict, v.qa or {}
    if not intact:
        return ReplayResult(**head, inputs_intact=False, reproduced=False, identical=False,
                            max_parameter_difference=None, max_covariance_difference=None,
                            message="an input session no longer matches its SHA-256")
    ctx = load_context(job_id)
    outcome = get_kind(ctx.kind).run(ctx)
    new = outcome.calibration
    fresh = dict(zip(new.parameter_names, _parameter_vector(new.parameters), strict=False))
    dp = max(abs(fresh[k] - stored[k]) for k in stored) if stored else 0.0
    scale = float(np.max(np.abs(np.diag(stored_cov)))) or 1.0
    dc = float(np.max(np.abs(new.covariance - stored_cov))) / scale
    ok = dp <= tol_parameter and dc <= tol_covariance
    # same input, same output bytes: the seed derives from the session's SHA-256, so a
    # replay on the same software recomputes the stored parameters and covariance exactly
    # (the covariance compared by the SHA-256 of its bytes; the parameters as the stored
    # JSON values, float by float: JSON floats round-trip, and PostgreSQL's jsonb keeps no
    # negative zero, which compares equal to 0.0 here as it should)
    fresh_bytes = (json.loads(json.dumps(new.parameters)),
                   pack(np.asarray(new.covariance, float))[3], new.variance_factor, new.dof)
    same = fresh_bytes == stored_bytes
    verdict_ok = _verdict_reproduced(ctx, outcome, verdict_then, qa_then)
    msg = ("reproduced" if ok else "NOT reproduced") + (
        " bit for bit" if same else "") + (
        f": max parameter difference {dp:.2e}, max covariance difference {dc:.2e} (relative)")
    if verdict_ok is not None:
        msg += (f"; QA verdict {verdict_then.upper()} reproduced" if verdict_ok else
                f"; QA verdict {verdict_then.upper()} NOT reproduced")
    return ReplayResult(**head, inputs_intact=True, reproduced=ok, identical=same,
                        max_parameter_difference=dp, max_covariance_difference=dc,
                        message=msg, verdict_reproduced=verdict_ok)


def _verdict_reproduced(ctx, outcome, verdict_then: str | None, qa_then: dict) -> bool | None:
    """Rebuild the job's QA checks (no rendering) with the tolerances recorded on the
    version and compare the verdict with the recorded one."""
    if verdict_then is None:
        return None
    from service.reports.checks import build_job_report
    from service.reports.render import build_context

    tol = qa_then.get("tolerances") or (ctx.network or {}).get("tolerances")
    report = build_job_report(ctx.kind, outcome.result, tol, build_context(ctx))
    return report["verdict"]["status"] == verdict_then


def _parameter_vector(parameters: dict) -> list[float]:
    """The estimated parameter values in ``parameter_names`` order, from a stored calibration.

    Multilateration stores stations/home (the names are x2, y3, ..., x0 ... in the 3-2-1 or
    free datum); wMPS stores poses (names T1.rot_x ... T1.T_z).
    """
    names = parameters.get("parameter_names") or []
    if "stations" in parameters:
        q = np.concatenate([np.ravel(parameters["stations"]), np.ravel(parameters["home"])])
        n = len(parameters["stations"])
        from metrology.multilateration.model import columns_from_names

        return q[columns_from_names(list(names), n)].tolist()
    from metrology.wmps import WmpsCalibration

    cal = WmpsCalibration.from_dict({**parameters, "covariance": np.zeros(
        (len(names), len(names))).tolist()})
    out = []
    for t in cal.transmitters:
        out.extend([*t.rotvec.tolist(), *t.T.tolist()])
    return out


def replay_network(network_id: str) -> list[dict]:
    """Replay every version of a network, oldest first."""
    with unit_of_work() as db:
        ids = list(db.execute(select(CalibrationVersion.id)
                              .where(CalibrationVersion.network_id == network_id)
                              .order_by(CalibrationVersion.number)).scalars())
    return [asdict(replay_version(i)) for i in ids]
