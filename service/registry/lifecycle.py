"""Life cycle of a calibration version: review, activation, supersession, retirement.

::

    candidate --approve--> approved --activate--> active --(next activation)--> superseded
        |                     |                     |                              |
        +--reject--> rejected +--reject / retire    +--retire--> retired <--retire-+
                                                    superseded --activate--> active (roll-back)

* Approval needs the ``reviewer`` role and a different person than the version's creator
  (``created_by``: the submitter of the calibration session) -- four eyes, also for admins.
  It records who, when, and the meaning of the signature ("reviewed residuals and
  uncertainties; approved for production use").
* Only an approved (or formerly active, i.e. approved and superseded) version can become
  active. Activation supersedes the previously active version in the same transaction,
  under the network row lock, so exactly one version is active at any moment; a partial
  unique index and a trigger (migration 0002) enforce the same in the database.
* One verdict per computation: a version carries its producing job's QA verdict
  (``qa_verdict``). Approving or activating a version whose verdict is not ``pass`` (``fail``,
  or not recorded) is refused (409, reason ``verdict_not_pass``) unless the reviewer gives an
  override with a written reason; the reason is stored on the version (``review_override``
  / ``activation_override``), carried by the audit event and printed on the version report.
  An override of a version that passed is refused (422, ``override_not_needed``). The
  database refuses the same moves without a recorded override (migration 0004).
* Every transition appends an audit event with the before / after state hash
  (:func:`service.registry.versions.state_hash`) in the caller's transaction.

Use cases never commit; the request dependency or ``unit_of_work`` does.
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit import append_event
from service.db.models import CalibrationVersion, Network, utcnow
from service.registry.versions import get_version, state_hash
from service.security import Actor, normalise_actor
from service.usecases.errors import Conflict, Forbidden, NotFound, Unprocessable, UseCaseError

# action -> statuses it may start from, and the status it leads to.
TRANSITIONS: dict[str, tuple[tuple[str, ...], str]] = {
    "approve": (("candidate",), "approved"),
    "reject": (("candidate", "approved"), "rejected"),
    "activate": (("approved", "superseded"), "active"),
    "retire": (("approved", "active", "superseded"), "retired"),
}
_PAST = {"approve": "approved", "reject": "rejected", "activate": "activated",
         "retire": "retired"}


class PreconditionFailed(UseCaseError):
    """The client's If-Match state hash is no longer the version's state (412)."""

    status, title, reason = 412, "Precondition failed", "stale_state"


@dataclass(frozen=True)
class TransitionResult:
    """The version after the transition and, for an activation, the one it superseded."""

    version: CalibrationVersion
    superseded: CalibrationVersion | None = None


def _lock_network(db: Session, network_id: str) -> Network:
    net = db.execute(select(Network).where(Network.id == network_id).with_for_update()
                     ).scalar_one_or_none()
    if net is None:
        raise NotFound(f"network {network_id!r} not found")
    return net


def _check(action: str, v: CalibrationVersion, if_match: str | None) -> str:
    allowed, target = TRANSITIONS[action]
    if if_match is not None and if_match.strip('"') != state_hash(v):
        raise PreconditionFailed(
            f"version {v.number} changed since it was read (it is now {v.status})",
            field="If-Match")
    if v.status not in allowed:
        raise Conflict(f"version {v.number} is {v.status}; only a version that is "
                       f"{' or '.join(allowed)} can be {_PAST[action]}", field="status",
                       reason="illegal_transition")
    return target


def _failed_checks(v: CalibrationVersion) -> list[str]:
    return list(((v.qa or {}).get("verdict") or {}).get("failed") or [])


def _gate(action: str, v: CalibrationVersion, override: str | None) -> dict | None:
    """The override record an approval / activation of ``v`` needs (None for a PASS
    version); raises if a non-PASS version comes without one, or a PASS one with one."""
    if v.qa_verdict == "pass":
        if override is not None:
            raise Unprocessable(f"version {v.number} passed its QA; {action} it without an "
                                "override", field="override", reason="override_not_needed")
        return None
    if override is None:
        failed = _failed_checks(v)
        what = (f"its QA verdict is FAIL (failed checks: {', '.join(failed) or 'see report'})"
                if v.qa_verdict == "fail" else "its QA verdict was not recorded")
        raise Conflict(f"version {v.number} cannot be {_PAST[action]}: {what}. A reviewer may "
                       f"{action} it anyway with a written reason: "
                       '{"override": {"reason": "..."}} in the request body',
                       field="override", reason="verdict_not_pass")
    return {"reason": override, "qa_verdict": v.qa_verdict, "failed_checks": _failed_checks(v)}


def _audit(db: Session, v: CalibrationVersion, actor: str, action: str, before: str,
           details: dict) -> None:
    append_event(db, actor=actor, action=f"version.{action}", subject_type="calibration_version",
                 subject_id=v.id, network_id=v.network_id,
                 before_sha256=state_hash(v, before), after_sha256=state_hash(v),
                 details={"number": v.number, "from": before, "to": v.status, **details})


def approve(db: Session, network_id: str, number: int, actor: Actor, meaning: str, *,
            override: str | None = None, if_match: str | None = None) -> TransitionResult:
    """candidate -> approved, signed by a reviewer who is not the version's creator.

    A version whose QA verdict is not pass needs ``override`` (the written reason)."""
    actor.require("reviewer")
    _lock_network(db, network_id)
    v = get_version(db, network_id, number)
    target = _check("approve", v, if_match)
    if normalise_actor(actor.name) == normalise_actor(v.created_by):
        raise Forbidden(f"{actor.name!r} created version {v.number} and cannot approve it; "
                        "a second person must review it", reason="self_approval")
    forced = _gate("approve", v, override)
    now, before = utcnow(), v.status
    v.status, v.reviewed_by, v.reviewed_at, v.review_meaning = target, actor.name, now, meaning
    v.review_override = override
    v.status_changed_at, v.status_changed_by = now, actor.name
    db.flush()
    _audit(db, v, actor.name, "approved", before,
           {"meaning": meaning, "qa_verdict": v.qa_verdict, "override": forced,
            "reviewed_at": v.reviewed_at.isoformat()})  # verification compares exactly
    return TransitionResult(v)


def reject(db: Session, network_id: str, number: int, actor: Actor, reason: str, *,
           if_match: str | None = None) -> TransitionResult:
    """candidate | approved -> rejected (terminal), with the reviewer's reason."""
    actor.require("reviewer")
    _lock_network(db, network_id)
    v = get_version(db, network_id, number)
    target = _check("reject", v, if_match)
    return TransitionResult(_move(db, v, target, actor.name, reason, "rejected"))


def retire(db: Session, network_id: str, number: int, actor: Actor, reason: str, *,
           if_match: str | None = None) -> TransitionResult:
    """approved | active | superseded -> retired (terminal). Retiring the active version
    leaves the network without one until another is activated."""
    actor.require("reviewer")
    _lock_network(db, network_id)
    v = get_version(db, network_id, number)
    target = _check("retire", v, if_match)
    return TransitionResult(_move(db, v, target, actor.name, reason, "retired"))


def activate(db: Session, network_id: str, number: int, actor: Actor,
             reason: str | None = None, *, override: str | None = None,
             if_match: str | None = None) -> TransitionResult:
    """approved | superseded -> active; the previously active version becomes superseded.

    A version whose QA verdict is not pass needs ``override`` (the written reason) at every
    activation, a roll-back included.

    Both changes and their audit events happen in one transaction under the network row
    lock: concurrent activations of one network serialise and leave exactly one active.
    """
    actor.require("reviewer")
    _lock_network(db, network_id)
    v = get_version(db, network_id, number)
    target = _check("activate", v, if_match)
    forced = _gate("activate", v, override)
    previous = db.execute(select(CalibrationVersion).where(
        CalibrationVersion.network_id == network_id, CalibrationVersion.status == "active")
    ).scalar_one_or_none()
    now = utcnow()
    if previous is not None:
        _move(db, previous, "superseded", actor.name,
              f"superseded by version {v.number}", "superseded",
              {"superseded_by": v.number}, now=now)
    before = v.status
    v.status, v.activated_by, v.activated_at = target, actor.name, now
    v.activation_override = override
    v.status_changed_at, v.status_changed_by, v.status_reason = now, actor.name, reason
    db.flush()
    _audit(db, v, actor.name, "activated", before,
           {"reason": reason, "supersedes": previous.number if previous else None,
            "qa_verdict": v.qa_verdict, "override": forced,
            "activated_at": v.activated_at.isoformat()})
    return TransitionResult(v, previous)


def _move(db: Session, v: CalibrationVersion, target: str, actor: str, reason: str | None,
          action: str, details: dict | None = None, *, now=None) -> CalibrationVersion:
    before = v.status
    v.status = target
    v.status_changed_at, v.status_changed_by, v.status_reason = now or utcnow(), actor, reason
    db.flush()
    _audit(db, v, actor, action, before, {"reason": reason, **(details or {})})
    return v
