"""History of a network's calibration: the diff of two versions and the drift timeline."""

from __future__ import annotations

import math
from itertools import pairwise
from typing import Any

from sqlalchemy.orm import Session

from metrology.adjustment.coverage import coverage_dof
from service.db.models import VERSION_STATUSES, CalibrationVersion
from service.registry.diff import Correction, Extracted, compare, extract
from service.registry.versions import get_version, load_covariance, versions_with_covariance
from service.usecases.errors import Unprocessable


def covariance_dof(v: CalibrationVersion) -> float:
    """dof of the variance factor the version's covariance was scaled by (inf when the
    covariance is a-priori: not scaled, or no dof)."""
    meta = (v.parameters or {}).get("meta") or {}
    if not meta.get("covariance_scaled_by_variance_factor", True):
        return math.inf
    return coverage_dof(v.variance_factor, v.dof)


def extracted(v: CalibrationVersion) -> Extracted:
    """A version as station blocks (its covariance must be loaded)."""
    return extract(v.kind, v.parameters, v.parameter_names, load_covariance(v), v.datum,
                   covariance_dof(v))


def version_ref(v: CalibrationVersion) -> dict[str, Any]:
    """How a diff or timeline names a version."""
    return {"number": v.number, "id": v.id, "status": v.status, "kind": v.kind,
            "created_at": v.created_at, "content_sha256": v.content_sha256,
            "variance_factor": v.variance_factor, "dof": v.dof}


def _shared_inputs(a: CalibrationVersion, b: CalibrationVersion) -> set[str]:
    return {i.get("sha256") for i in a.inputs} & {i.get("sha256") for i in b.inputs} - {None}


def diff_versions(db: Session, network_id: str, number_from: int, number_to: int, *,
                  alpha: float = 0.05, correction: Correction = "bonferroni") -> dict[str, Any]:
    """Per-parameter changes and per-station drift tests from one version to another."""
    a = get_version(db, network_id, number_from, covariance=True)
    b = get_version(db, network_id, number_to, covariance=True)
    if a.kind != b.kind:
        raise Unprocessable(f"version {a.number} is {a.kind} and version {b.number} is "
                            f"{b.kind}; only versions of one kind can be compared",
                            field="to", reason="kind_mismatch")
    out = compare(extracted(a), extracted(b), alpha=alpha, correction=correction)
    shared = _shared_inputs(a, b)
    if shared:
        out["notes"].append(
            f"the versions share {len(shared)} input session(s): they are not independent, "
            "so sqrt(var_a + var_b) overstates the uncertainty of the change")
    return {"network_id": network_id, "from": version_ref(a), "to": version_ref(b), **out}


#: what a timeline keeps of a station's entry in :func:`compare`
STATION_TEST = ("components", "change", "u_change", "distance", "u_distance", "mahalanobis",
                "dof", "dof_variance", "critical_value", "p_value", "significant")


def station_test(entry: dict[str, Any]) -> dict[str, Any]:
    """A station's change and drift test from a :func:`compare` entry (distance and
    u_distance None where the station has no position)."""
    return {k: entry.get(k) for k in STATION_TEST}


def drift_timeline(db: Session, network_id: str, *, statuses: list[str] | None = None,
                   alpha: float = 0.05, correction: Correction = "bonferroni"
                   ) -> dict[str, Any]:
    """Per station: change from the first version to every later one, with uncertainty.

    Versions are taken by number (optionally only some statuses). Each later version is
    compared with the first as in :func:`diff_versions`; versions of another kind than the
    first are skipped.
    """
    versions = versions_with_covariance(db, network_id, statuses)
    out: dict[str, Any] = {"network_id": network_id, "alpha": alpha, "correction": correction,
                           "reference": None, "versions": [], "stations": []}
    if not versions:
        return out
    first = versions[0]
    ref = extracted(first)
    out["reference"] = version_ref(first)
    series: dict[str, list[dict[str, Any]]] = {
        k: [] for k, blk in ref.blocks.items() if blk.tested}
    for v in versions:
        if v.kind != first.kind:
            continue
        out["versions"].append(version_ref(v))
        res = compare(ref, extracted(v), alpha=alpha, correction=correction)
        for s in res["stations"]:
            if s["station"] not in series:
                continue
            series[s["station"]].append({
                "number": v.number, "status": v.status, "created_at": v.created_at,
                **station_test(s)})
    out["stations"] = [{"station": k, "points": pts,
                        "drift_detected": any(p["significant"] for p in pts)}
                       for k, pts in series.items()]
    return out


#: versions the consecutive drift leaves out: a rejected calibration is not the network's
CONSECUTIVE_SKIPS = ("rejected",)


def consecutive_drift(db: Session, network_id: str, *, last: int = 20, alpha: float = 0.05,
                      correction: Correction = "bonferroni") -> dict[str, Any]:
    """Per station: the change between each version and the one before it, over the newest
    ``last`` versions that are not rejected (those of the newest one's kind), each pair
    tested as in :func:`diff_versions` (``correction`` over the stations of a pair; none
    across pairs: with n pairs an unchanged station is flagged in some pair up to n alpha
    of the time). Lengths in mm (the versions' unit)."""
    statuses = [s for s in VERSION_STATUSES if s not in CONSECUTIVE_SKIPS]
    versions = versions_with_covariance(db, network_id, statuses, newest=last)
    kind = versions[-1].kind if versions else None
    versions = [v for v in versions if v.kind == kind]
    out: dict[str, Any] = {"network_id": network_id, "alpha": alpha, "correction": correction,
                           "kind": kind, "last": last, "skipped_statuses": CONSECUTIVE_SKIPS,
                           "versions": [version_ref(v) for v in versions],
                           "pairs": [], "stations": []}
    series: dict[str, list[dict[str, Any]]] = {}
    prev = extracted(versions[0]) if versions else None
    for a, b in pairwise(versions):
        cur = extracted(b)
        res = compare(prev, cur, alpha=alpha, correction=correction)
        out["pairs"].append({"from": a.number, "to": b.number, "notes": res["notes"]})
        for s in res["stations"]:
            if not s["tested"]:
                continue
            series.setdefault(s["station"], []).append({
                "from": a.number, "to": b.number, **station_test(s)})
        prev = cur
    out["stations"] = [{"station": k, "steps": steps,
                        "drift_detected": any(p["significant"] for p in steps)}
                       for k, steps in series.items()]
    return out
