"""Creating and reading calibration versions: numbered per network without gaps or duplicates.

The number is taken under a row lock of the network (``SELECT ... FOR UPDATE``; SQLite
serialises writers anyway, its transactions start with ``BEGIN IMMEDIATE``) and the unique
key (network_id, number) is the backstop. A version's calibration content never changes
after creation (the database refuses it, migration 0002); only its life-cycle columns move
(see :mod:`service.registry.lifecycle`).

Two hashes identify a version:

* ``content_sha256`` -- SHA-256 of the canonical JSON of everything the calibration *is*
  (parameters, covariance hash, datum, statistics, inputs and solver provenance, network,
  number, creator and -- for versions created since migration 0004 -- the producing job's
  QA verdict with its checks and tolerances). Fixed at creation; :func:`verify_content`
  recomputes it.
* :func:`state_hash` -- SHA-256 of ``"<content_sha256>:<status>"``: the version *in its
  life-cycle state*. Audit events of transitions carry it as before / after hash; it is the
  HTTP ETag of a version's representation.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import Select, and_, func, select
from sqlalchemy.orm import Session, undefer

import metrology
from service.audit import append_event
from service.db.jsonvalues import hashed_form, stored_form
from service.db.models import CalibrationVersion, Network
from service.registry.arrays import pack, unpack
from service.usecases.errors import NotFound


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


def _canonical(body: dict[str, Any]) -> str:
    """Sorted, compact JSON of ``body`` in :func:`service.db.jsonvalues.hashed_form` (the
    same text before and after a PostgreSQL JSONB round trip)."""
    return json.dumps(hashed_form(body), sort_keys=True, separators=(",", ":"),
                      ensure_ascii=True)


def content_hash(parameters: dict, covariance_sha256: str, datum: dict, inputs: list,
                 **provenance: Any) -> str:
    """SHA-256 of the canonical JSON of a version's content.

    ``provenance`` adds the remaining immutable fields (network_id, number, kind,
    parameter_names, variance_factor, dof, residual_stats, solver, job_id, created_by).
    """
    body = {"parameters": parameters, "covariance_sha256": covariance_sha256,
            "datum": datum, "inputs": inputs, **provenance}
    return hashlib.sha256(_canonical(body).encode()).hexdigest()


def _provenance(v: CalibrationVersion) -> dict[str, Any]:
    out = {"network_id": v.network_id, "number": v.number, "kind": v.kind,
           "parameter_names": v.parameter_names, "variance_factor": v.variance_factor,
           "dof": v.dof, "residual_stats": v.residual_stats, "solver": v.solver,
           "job_id": v.job_id, "created_by": v.created_by}
    if v.qa_verdict is not None or v.qa is not None:
        # versions stored before the verdict was recorded keep their original hash
        out["qa_verdict"], out["qa"] = v.qa_verdict, v.qa
    return out


QA_KEYS = ("schema_version", "verdict", "checks", "tolerances")


def qa_of_report(report: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """What a version keeps of its job's QA report: verdict, checks, tolerances.

    The version report is built from exactly these (plus drift, which only warns), so the
    job and its version show one verdict.
    """
    if not report or not isinstance(report.get("verdict"), Mapping):
        return None
    return json.loads(json.dumps({k: report.get(k) for k in QA_KEYS}))


def state_hash(version: CalibrationVersion, status: str | None = None) -> str:
    """SHA-256 of ``"<content_sha256>:<status>"`` (the version's current or given status)."""
    return hashlib.sha256(
        f"{version.content_sha256}:{status or version.status}".encode()).hexdigest()


def create_version(db: Session, *, network_id: str, job_id: str, calib: NewCalibration,
                   inputs: list[dict], actor: str,
                   qa: Mapping[str, Any] | None = None) -> CalibrationVersion:
    """Insert the next version (status candidate) of ``network_id`` and audit it.

    ``qa``: the producing job's QA (:func:`qa_of_report`); its verdict becomes the
    version's ``qa_verdict``. Without it the verdict is not recorded (null), and approving
    or activating the version needs an override like a failed one.

    Runs in the caller's transaction; the network row stays locked until it commits, so
    concurrent calibrations of one network are numbered 1, 2, 3 ... in commit order.
    """
    net = db.execute(select(Network).where(Network.id == network_id).with_for_update()
                     ).scalar_one_or_none()
    if net is None:
        raise NotFound(f"network {network_id!r} not found")
    net.last_version += 1
    raw, shape, dtype, cov_sha = pack(calib.covariance)
    solver = {"software": "lvmcal", "version": metrology.__version__, **calib.solver}
    # what is hashed is stored as every backend gives it back (no -0.0: JSONB drops it)
    params, datum, inputs = (stored_form(x) for x in (calib.parameters, calib.datum, inputs))
    version = CalibrationVersion(
        network_id=network_id, number=net.last_version, status="candidate", kind=calib.kind,
        job_id=job_id, parameters=params, parameter_names=list(calib.parameter_names),
        datum=datum, variance_factor=stored_form(calib.variance_factor), dof=calib.dof,
        residual_stats=stored_form(calib.residual_stats), covariance=raw,
        covariance_shape=shape, covariance_dtype=dtype, covariance_sha256=cov_sha,
        inputs=inputs, solver=stored_form(solver), created_by=actor,
        qa=stored_form(dict(qa)) if qa else None,
        qa_verdict=(qa or {}).get("verdict", {}).get("status") if qa else None,
    )
    version.content_sha256 = content_hash(params, cov_sha, datum, inputs,
                                          **_provenance(version))
    db.add(version)
    db.flush()
    append_event(db, actor=actor, action="version.created", subject_type="calibration_version",
                 subject_id=version.id, network_id=network_id, after_sha256=state_hash(version),
                 details={"number": version.number, "job_id": job_id, "kind": calib.kind,
                          "content_sha256": version.content_sha256,
                          "qa_verdict": version.qa_verdict,
                          "failed_checks": list(((qa or {}).get("verdict") or {})
                                                .get("failed") or [])})
    return version


def load_covariance(version: CalibrationVersion) -> np.ndarray:
    """The version's covariance matrix (loads the deferred column; verifies its SHA-256)."""
    return unpack(version.covariance, version.covariance_shape, version.covariance_dtype,
                  version.covariance_sha256)


def verify_content(version: CalibrationVersion) -> list[str]:
    """Problems found recomputing the version's hashes from its stored columns (empty = ok)."""
    problems = []
    if hashlib.sha256(version.covariance).hexdigest() != version.covariance_sha256:
        problems.append("stored covariance does not match covariance_sha256")
    expected = content_hash(version.parameters, version.covariance_sha256, version.datum,
                            version.inputs, **_provenance(version))
    if expected != version.content_sha256:
        problems.append("stored content does not match content_sha256")
    return problems


# ---------------------------------------------------------------------------- queries
def _by_network(network_id: str) -> Select:
    return select(CalibrationVersion).where(CalibrationVersion.network_id == network_id)


def get_version(db: Session, network_id: str, number: int, *, covariance: bool = False,
                for_update: bool = False) -> CalibrationVersion:
    """Version ``number`` of ``network_id`` (404 if absent); the covariance only if asked."""
    stmt = _by_network(network_id).where(CalibrationVersion.number == number)
    if covariance:
        stmt = stmt.options(undefer(CalibrationVersion.covariance))
    if for_update:
        stmt = stmt.with_for_update()
    v = db.execute(stmt).scalar_one_or_none()
    if v is None:
        _require_network(db, network_id)
        raise NotFound(f"network {network_id!r} has no calibration version {number}")
    return v


def get_active(db: Session, network_id: str) -> CalibrationVersion:
    """The network's active version (404 when none is active)."""
    v = db.execute(_by_network(network_id).where(CalibrationVersion.status == "active")
                   ).scalar_one_or_none()
    if v is None:
        _require_network(db, network_id)
        raise NotFound(f"network {network_id!r} has no active calibration version",
                       reason="no_active_version")
    return v


def list_versions(db: Session, network_id: str, *, status: str | None = None,
                  kind: str | None = None, limit: int = 50, after: int | None = None,
                  newest_first: bool = False) -> list[CalibrationVersion]:
    """Versions by ascending number (descending with ``newest_first``), after cursor
    ``after`` (a version number)."""
    _require_network(db, network_id)
    number = CalibrationVersion.number
    stmt = _by_network(network_id).order_by(number.desc() if newest_first else number)
    stmt = stmt.limit(limit)
    if status:
        stmt = stmt.where(CalibrationVersion.status == status)
    if kind:
        stmt = stmt.where(CalibrationVersion.kind == kind)
    if after is not None:
        stmt = stmt.where(number < after if newest_first else number > after)
    return list(db.execute(stmt).scalars())


def versions_with_covariance(db: Session, network_id: str,
                             statuses: list[str] | None = None,
                             newest: int | None = None) -> list[CalibrationVersion]:
    """A network's versions by number (only ``statuses`` if given; only the ``newest`` n
    if given), covariances loaded (for drift timelines)."""
    _require_network(db, network_id)
    stmt = (_by_network(network_id).options(undefer(CalibrationVersion.covariance))
            .order_by(CalibrationVersion.number.desc()))
    if statuses:
        stmt = stmt.where(CalibrationVersion.status.in_(statuses))
    if newest is not None:
        stmt = stmt.limit(newest)
    return list(db.execute(stmt).scalars())[::-1]


def version_numbers(db: Session, network_id: str) -> list[int]:
    """Every version number of a network, ascending."""
    return list(db.execute(select(CalibrationVersion.number)
                           .where(CalibrationVersion.network_id == network_id)
                           .order_by(CalibrationVersion.number)).scalars())


def versions_overview(db: Session, network_ids: list[str]) -> dict[str, dict[str, Any]]:
    """Per network id: ``active`` and ``latest`` version (each None or a dict of number,
    status and qa_verdict), in two queries whatever the number of networks."""
    out: dict[str, dict[str, Any]] = {n: {"active": None, "latest": None} for n in network_ids}
    if not network_ids:
        return out
    cols = (CalibrationVersion.network_id, CalibrationVersion.number, CalibrationVersion.status,
            CalibrationVersion.qa_verdict)

    def brief(row) -> dict[str, Any]:
        return {"number": row.number, "status": row.status, "qa_verdict": row.qa_verdict}

    for row in db.execute(select(*cols).where(CalibrationVersion.network_id.in_(network_ids),
                                              CalibrationVersion.status == "active")):
        out[row.network_id]["active"] = brief(row)
    newest = (select(CalibrationVersion.network_id, func.max(CalibrationVersion.number)
                     .label("number"))
              .where(CalibrationVersion.network_id.in_(network_ids))
              .group_by(CalibrationVersion.network_id).subquery())
    for row in db.execute(select(*cols).join(newest, and_(
            CalibrationVersion.network_id == newest.c.network_id,
            CalibrationVersion.number == newest.c.number))):
        out[row.network_id]["latest"] = brief(row)
    return out


def _require_network(db: Session, network_id: str) -> Network:
    net = db.get(Network, network_id)
    if net is None:
        raise NotFound(f"network {network_id!r} not found")
    return net


def verify_all_versions(db: Session, *, batch: int = 200) -> tuple[int, list[str]]:
    """(versions checked, problems) re-hashing every stored version's content and covariance.

    The database refuses changes to a version (migration 0002); this detects changes made
    around that guard (e.g. by a superuser with triggers disabled).
    """
    problems: list[str] = []
    count, last = 0, ""
    while True:
        rows = db.execute(select(CalibrationVersion).options(undefer(CalibrationVersion.covariance))
                          .where(CalibrationVersion.id > last).order_by(CalibrationVersion.id)
                          .limit(batch)).scalars().all()
        if not rows:
            break
        for v in rows:
            problems += [f"version {v.network_id} #{v.number}: {p}" for p in verify_content(v)]
            count, last = count + 1, v.id
        db.expunge_all()
    return count, problems[:50]
