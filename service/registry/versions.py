"""Creating calibration versions: numbered per network without gaps or duplicates.

The number is taken under a row lock of the network (``SELECT ... FOR UPDATE``; SQLite
serialises writers anyway) and the unique key (network_id, number) is the backstop.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

import metrology
from service.audit import append_event
from service.db.models import CalibrationVersion, Network
from service.registry.arrays import pack, unpack


@dataclass(frozen=True)
class NewCalibration:
    """What a calibration job hands to the registry."""

    kind: str
    parameters: dict[str, Any]  # engine calibration dict without its covariance
    parameter_names: list[str]
    covariance: np.ndarray
    datum: dict[str, Any]
    variance_factor: float | None
    dof: int | None
    residual_stats: dict[str, Any] = field(default_factory=dict)
    solver: dict[str, Any] = field(default_factory=dict)


def content_hash(parameters: dict, covariance_sha256: str, datum: dict, inputs: list) -> str:
    body = json.dumps({"parameters": parameters, "covariance_sha256": covariance_sha256,
                       "datum": datum, "inputs": inputs}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(body.encode()).hexdigest()


def create_version(db: Session, *, network_id: str, job_id: str, calib: NewCalibration,
                   inputs: list[dict], actor: str) -> CalibrationVersion:
    """Insert the next version (status candidate) of ``network_id`` and audit it."""
    net = db.execute(select(Network).where(Network.id == network_id).with_for_update()
                     ).scalar_one()
    net.last_version += 1
    raw, shape, dtype, cov_sha = pack(calib.covariance)
    solver = {"software": "lvmcal", "version": metrology.__version__, **calib.solver}
    version = CalibrationVersion(
        network_id=network_id, number=net.last_version, status="candidate", kind=calib.kind,
        job_id=job_id, parameters=calib.parameters, parameter_names=calib.parameter_names,
        datum=calib.datum, variance_factor=calib.variance_factor, dof=calib.dof,
        residual_stats=calib.residual_stats, covariance=raw, covariance_shape=shape,
        covariance_dtype=dtype, covariance_sha256=cov_sha, inputs=inputs, solver=solver,
        content_sha256=content_hash(calib.parameters, cov_sha, calib.datum, inputs),
        created_by=actor,
    )
    db.add(version)
    db.flush()
    append_event(db, actor=actor, action="version.created", subject_type="calibration_version",
                 subject_id=version.id, network_id=network_id, after_sha256=version.content_sha256,
                 details={"number": version.number, "job_id": job_id, "kind": calib.kind})
    return version


def load_covariance(version: CalibrationVersion) -> np.ndarray:
    return unpack(version.covariance, version.covariance_shape, version.covariance_dtype,
                  version.covariance_sha256)
