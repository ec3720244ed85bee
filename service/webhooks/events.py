"""From audit events to deliveries, in the transaction of the change they report.

:func:`service.audit.chain.append_event` calls :func:`on_audit_event` for every event it
appends; the audit actions ``job.succeeded``, ``job.failed``, ``version.created``,
``version.approved`` and ``version.activated`` are webhook event types of the same name.
A ``version.created`` whose drift test against the previous version of the same kind
flags a station (:func:`service.registry.diff.compare`, the defaults of ``GET
.../versions/diff``) also yields ``drift.flagged``, once per version.

One delivery per subscription of the network that wants the type; its body is built here,
once, and stored (the bytes that are signed and sent on every attempt). Event keys
(``audit:<seq>``, ``drift:<version id>``) are unique per subscription, so nothing is
enqueued twice; the deliveries commit -- or roll back -- with the change itself.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, undefer

from schemas.webhooks import EVENT_ADAPTER
from service.db.models import AuditEvent, CalibrationVersion, Job, utcnow
from service.db.webhook_models import WebhookDelivery, WebhookSubscription
from service.webhooks.dispatch import request_delivery_after_commit
from service.webhooks.settings import webhook_settings

log = logging.getLogger(__name__)

JOB_EVENTS = ("job.succeeded", "job.failed")
VERSION_EVENTS = ("version.created", "version.approved", "version.activated")
DRIFT_ALPHA, DRIFT_CORRECTION = 0.05, "bonferroni"


def on_audit_event(db: Session, ev: AuditEvent) -> None:
    """Enqueue the deliveries ``ev`` stands for (nothing for other actions or networks
    without a subscription that wants them)."""
    if ev.network_id is None or ev.action not in (*JOB_EVENTS, *VERSION_EVENTS):
        return
    subs = list(db.execute(select(WebhookSubscription).where(
        WebhookSubscription.network_id == ev.network_id,
        WebhookSubscription.deleted_at.is_(None))).scalars())
    if not subs:
        return
    data = _job_data(db, ev) if ev.action in JOB_EVENTS else _version_data(db, ev)
    enqueue(db, subs, ev.action, f"audit:{ev.seq}", {"type": ev.action, "timestamp": ev.at,
                                                      "data": data})
    if ev.action == "version.created" and _wanting(subs, "drift.flagged"):
        drift = _drift_data(db, ev)
        if drift is not None:
            enqueue(db, subs, "drift.flagged", f"drift:{ev.subject_id}",
                    {"type": "drift.flagged", "timestamp": ev.at, "data": drift})


def _wanting(subs: list[WebhookSubscription], event_type: str) -> list[WebhookSubscription]:
    return [s for s in subs if s.event_types is None or event_type in s.event_types]


def enqueue(db: Session, subs: list[WebhookSubscription], event_type: str, key: str,
            event: dict[str, Any]) -> list[WebhookDelivery]:
    """One pending delivery of ``event`` per subscription wanting ``event_type`` that has
    none for ``key`` yet; due at once."""
    wanting = _wanting(subs, event_type)
    if not wanting:
        return []
    have = set(db.execute(select(WebhookDelivery.subscription_id).where(
        WebhookDelivery.event_key == key,
        WebhookDelivery.subscription_id.in_([s.id for s in wanting]))).scalars())
    body = EVENT_ADAPTER.dump_json(EVENT_ADAPTER.validate_python(event)).decode()
    now, attempts = utcnow(), webhook_settings().max_attempts
    out = [WebhookDelivery(subscription_id=s.id, network_id=s.network_id,
                           event_type=event_type, event_key=key, body=body, status="pending",
                           attempts=0, max_attempts=attempts, next_attempt_at=now,
                           created_at=now)
           for s in wanting if s.id not in have]
    db.add_all(out)
    db.flush()
    if out:
        request_delivery_after_commit(db)
    return out


def _job_data(db: Session, ev: AuditEvent) -> dict[str, Any]:
    job = db.get(Job, ev.subject_id)
    details = ev.details or {}
    succeeded = ev.action == "job.succeeded"
    created = db.execute(select(CalibrationVersion.id, CalibrationVersion.number).where(
        CalibrationVersion.job_id == job.id)).first() if succeeded else None
    links = {"job": f"/v1/jobs/{job.id}", "report": f"/v1/jobs/{job.id}/report"}
    if succeeded:
        links["result"] = f"/v1/jobs/{job.id}/result"
    if created is not None:
        links["created_version"] = f"/v1/networks/{job.network_id}/versions/{created.number}"
    return {"job_id": job.id, "network_id": job.network_id, "kind": job.kind,
            "status": "succeeded" if succeeded else "failed",
            "attempt": details.get("attempt", job.attempts),
            "qa_verdict": (details.get("summary") or {}).get("qa_verdict") if succeeded
            else "fail",
            "error": None if succeeded else {"reason": str(details.get("reason") or "unknown"),
                                             "message": str(details.get("message") or ""),
                                             "field": details.get("field")},
            "created_version": None if created is None else {"id": created.id,
                                                             "number": created.number},
            "audit_seq": ev.seq, "links": links}


def _version_links(v: CalibrationVersion) -> dict[str, str]:
    base = f"/v1/networks/{v.network_id}/versions/{v.number}"
    links = {"version": base, "report": f"{base}/report", "record": f"{base}/record.json"}
    if v.job_id:
        links["job"] = f"/v1/jobs/{v.job_id}"
    return links


def _version_data(db: Session, ev: AuditEvent) -> dict[str, Any]:
    v = db.get(CalibrationVersion, ev.subject_id)
    details = ev.details or {}
    override = (details.get("override") or {}).get("reason")
    return {"version_id": v.id, "network_id": v.network_id, "number": v.number,
            "kind": v.kind, "status": details.get("to", v.status), "qa_verdict": v.qa_verdict,
            "job_id": v.job_id, "actor": ev.actor, "override": override,
            "supersedes": details.get("supersedes"), "audit_seq": ev.seq,
            "links": _version_links(v)}


def _drift_data(db: Session, ev: AuditEvent) -> dict[str, Any] | None:
    """The drift.flagged data of a new version, None when no station is flagged (or the
    test cannot be made). Never fails the change that created the version."""
    from service.registry.diff import compare
    from service.registry.history import extracted

    try:
        new = db.get(CalibrationVersion, ev.subject_id)
        prev = db.execute(select(CalibrationVersion).options(
            undefer(CalibrationVersion.covariance)).where(
            CalibrationVersion.network_id == new.network_id,
            CalibrationVersion.kind == new.kind, CalibrationVersion.number < new.number)
            .order_by(CalibrationVersion.number.desc()).limit(1)).scalar_one_or_none()
        if prev is None:
            return None
        res = compare(extracted(prev), extracted(new), alpha=DRIFT_ALPHA,
                      correction=DRIFT_CORRECTION)
    except Exception:
        log.warning("drift test of version %s for webhooks failed", ev.subject_id,
                    exc_info=True)
        return None
    if not res["flagged_stations"]:
        return None
    keys = ("station", "mahalanobis", "dof", "p_value", "critical_value", "distance",
            "u_distance")
    net = new.network_id
    return {"network_id": net, "version_id": new.id, "number": new.number,
            "previous_version_id": prev.id, "previous_number": prev.number,
            "flagged_stations": res["flagged_stations"],
            "stations": [{k: s.get(k) for k in keys} for s in res["stations"]
                         if s["significant"]],
            "alpha": DRIFT_ALPHA, "correction": DRIFT_CORRECTION, "audit_seq": ev.seq,
            "links": {"diff": f"/v1/networks/{net}/versions/diff?from={prev.number}"
                              f"&to={new.number}",
                      "drift": f"/v1/networks/{net}/drift", **_version_links(new)}}
