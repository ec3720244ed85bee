"""Cross-checks of the records against the audit events about them.

The chain proves the events were not changed; this proves the records agree with the
events, so a record changed, inserted or left behind around the database's guards (a
forged approval, a version or job whose events were removed) is found:

* every **network** has its ``network.created`` event;
* every **session** has its ``session.uploaded`` event, with the session's SHA-256;
* every **job** is named by the ``session.uploaded`` event of its session, and a job that
  succeeded / failed has that as its last outcome event (``job.succeeded`` / ``job.failed``);
* every **calibration version** has one ``version.created`` event (its number, job, content
  hash and candidate state hash); replaying its transition events (each from the state the
  previous one left, with the before / after state hashes) ends in the version's status;
* an **approval** (``reviewed_by / reviewed_at / review_meaning / review_override``) is the
  last ``version.approved`` event: the same person (normalised names), meaning and override,
  recorded at most ``record_slack_s`` before the event; the approver is not the creator;
* an **activation** (``activated_by / activated_at / activation_override``) is the last
  ``version.activated`` event in the same way;
* every event names a subject that exists (networks, sessions, jobs, versions, API keys,
  webhooks, webhook deliveries).

Records and events must be read in one snapshot (:func:`service.audit.chain.verify_chain`
gives it one), or a change committed in between would look like a disagreement.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit.settings import audit_settings
from service.db.base import Base
from service.db.models import AuditEvent, CalibrationVersion, Job, MeasurementSession, Network

#: subject_type of an event -> the table its subject lives in (skipped if absent)
SUBJECT_TABLES = {"network": "networks", "session": "sessions", "job": "jobs",
                  "calibration_version": "calibration_versions", "api_key": "api_keys",
                  "webhook": "webhook_subscriptions", "webhook_delivery": "webhook_deliveries"}
#: transition event -> the status it leads to
TRANSITION_TO = {"version.approved": "approved", "version.rejected": "rejected",
                 "version.activated": "active", "version.superseded": "superseded",
                 "version.retired": "retired"}
_OUTCOMES = ("job.succeeded", "job.failed")
_MISSING: Any = object()


@dataclass(frozen=True)
class _Ev:
    seq: int
    action: str
    actor: str
    at: datetime
    network_id: str | None
    before: str | None
    after: str | None
    details: dict


def _parse(stamp: Any) -> datetime | None:
    try:
        t = datetime.fromisoformat(str(stamp))
    except ValueError:
        return None
    return t if t.tzinfo else t.replace(tzinfo=UTC)


def _norm(name: str | None) -> str | None:
    from service.security import normalise_actor

    return None if name is None else normalise_actor(name)


def _state_hash(v: Any, status: str) -> str:
    from service.registry.versions import state_hash

    return state_hash(v, status)  # a row with content_sha256 will do


#: the details of version events the checks read (the rest is not kept in memory)
_VERSION_DETAILS = ("number", "job_id", "content_sha256", "from", "to", "meaning", "override",
                    "reviewed_at", "activated_at")


class _Events:
    """What the records are checked against, read once in seq order and kept small: the
    version events (with the details the checks read), each job's last outcome, each
    session's uploads, the networks created, and the first event naming each subject."""

    def __init__(self, db: Session, batch: int):
        self.versions: dict[str, list[_Ev]] = defaultdict(list)
        self.outcomes: dict[str, str] = {}  # job id -> its last job.succeeded / job.failed
        self.uploads: dict[str, list[_Ev]] = defaultdict(list)  # session id -> uploads
        self.networks: set[str] = set()
        self.subjects: dict[str, dict[str, int]] = defaultdict(dict)  # type -> id -> seq
        last = 0
        cols = (AuditEvent.seq, AuditEvent.action, AuditEvent.actor, AuditEvent.at,
                AuditEvent.subject_type, AuditEvent.subject_id, AuditEvent.network_id,
                AuditEvent.before_sha256, AuditEvent.after_sha256, AuditEvent.details)
        while True:
            rows = db.execute(select(*cols).where(AuditEvent.seq > last)
                              .order_by(AuditEvent.seq).limit(batch)).all()
            if not rows:
                break
            for row in rows:
                self._add(row)
                last = int(row.seq)

    def _add(self, row: Any) -> None:
        seq, action, stype, sid, details = (int(row.seq), row.action, row.subject_type,
                                            row.subject_id, row.details or {})
        self.subjects[stype].setdefault(sid, seq)
        if stype == "calibration_version":
            self.versions[sid].append(_Ev(
                seq, action, row.actor, row.at, row.network_id, row.before_sha256,
                row.after_sha256, {k: details[k] for k in _VERSION_DETAILS if k in details}))
        elif stype == "job":
            if action in _OUTCOMES:
                self.outcomes[sid] = action
        elif action == "session.uploaded":
            job_id = details.get("job_id")
            self.uploads[sid].append(_Ev(seq, action, row.actor, row.at, row.network_id, None,
                                         row.after_sha256, {"job_id": job_id}))
            if job_id:
                self.subjects["job"].setdefault(job_id, seq)
        elif action == "network.created":
            self.networks.add(sid)


class _Check:
    def __init__(self, slack_s: float):
        self.problems: list[str] = []
        self.slack = timedelta(seconds=slack_s)

    def add(self, text: str) -> None:
        self.problems.append(text)

    def detail(self, where: str, ev: _Ev, key: str, expected: Any) -> None:
        """``ev.details[key]`` must be ``expected`` (not checked if the event lacks it)."""
        got = ev.details.get(key, _MISSING)
        if got is not _MISSING and got != expected:
            self.add(f"{where}: {key} is {expected!r}, its {ev.action} event ({ev.seq}) says "
                     f"{got!r}")

    def signed(self, where: str, what: str, by: str | None, at: datetime | None,
               override: str | None, ev: _Ev | None, event_override: Any) -> None:
        """A recorded signature (approval / activation) is the one its event carries."""
        if by is None:
            if ev is not None:
                self.add(f"{where}: {ev.action} event ({ev.seq}) by {ev.actor!r}, but the "
                         f"version has no {what} recorded")
            return
        if ev is None:
            self.add(f"{where}: {what} by {by!r} is recorded, but there is no "
                     f"version.{'approved' if what == 'approval' else 'activated'} event")
            return
        if _norm(by) != _norm(ev.actor):
            self.add(f"{where}: {what} recorded as by {by!r}, its {ev.action} event "
                     f"({ev.seq}) was signed by {ev.actor!r}")
        stamp = ev.details.get(f"{'reviewed' if what == 'approval' else 'activated'}_at")
        if stamp is not None:  # the event carries the recorded time: exactly that
            ok = at is not None and _parse(stamp) == at
        else:  # the event was appended right after the row was written
            ok = at is not None and ev.at - self.slack <= at <= ev.at
        if not ok:
            self.add(f"{where}: {what} recorded at {at.isoformat() if at else None}, its "
                     f"{ev.action} event ({ev.seq}) at {stamp or ev.at.isoformat()}")
        if event_override is not _MISSING:
            reason = (event_override or {}).get("reason") if isinstance(
                event_override, dict) else event_override
            if reason != override:
                self.add(f"{where}: {what} override {override!r}, its {ev.action} event "
                         f"({ev.seq}) says {reason!r}")


def _version(c: _Check, v: Any, evs: list[_Ev]) -> None:
    where = f"version {v.network_id} #{v.number}"
    created = [e for e in evs if e.action == "version.created"]
    if not created:
        c.add(f"{where}: no version.created event (the version has no audit trail)")
        return
    first = created[0]
    if len(created) > 1 or evs[0] is not first:
        c.add(f"{where}: version.created is not its one first event "
              f"(events {', '.join(str(e.seq) for e in created)})")
    if first.network_id != v.network_id:
        c.add(f"{where}: its version.created event ({first.seq}) is of network "
              f"{first.network_id!r}")
    for key, expected in (("number", v.number), ("job_id", v.job_id),
                          ("content_sha256", v.content_sha256)):
        c.detail(where, first, key, expected)
    status = "candidate"
    if first.after != _state_hash(v, status):
        c.add(f"{where}: its version.created event ({first.seq}) carries another state hash "
              "(the version's content hash changed)")
    for ev in evs[evs.index(first) + 1:]:
        target = TRANSITION_TO.get(ev.action)
        if target is None:
            continue
        if (ev.before != _state_hash(v, status)
                or ev.details.get("from", status) != status):
            c.add(f"{where}: {ev.action} event ({ev.seq}) does not start from {status}, the "
                  "state the previous events left")
        status = ev.details.get("to", target)
        if status != target or ev.after != _state_hash(v, status):
            c.add(f"{where}: {ev.action} event ({ev.seq}) does not lead to {target}")
    if v.status != status:
        c.add(f"{where}: status is {v.status}, its events leave it {status}")
    approved = [e for e in evs if e.action == "version.approved"]
    a = approved[-1] if approved else None
    c.signed(where, "approval", v.reviewed_by, v.reviewed_at, v.review_override, a,
             a.details.get("override", _MISSING) if a else _MISSING)
    if a is not None and v.reviewed_by is not None:
        c.detail(where, a, "meaning", v.review_meaning)
    if v.reviewed_by is not None and _norm(v.reviewed_by) == _norm(v.created_by):
        c.add(f"{where}: approved by its creator {v.created_by!r} (four eyes)")
    activated = [e for e in evs if e.action == "version.activated"]
    b = activated[-1] if activated else None
    c.signed(where, "activation", v.activated_by, v.activated_at, v.activation_override, b,
             b.details.get("override", _MISSING) if b else _MISSING)


def _job(c: _Check, job: Any, events: _Events) -> None:
    where = f"job {job.id}"
    uploads = events.uploads.get(job.session_id) or []
    if not uploads:
        c.add(f"{where}: no session.uploaded event for its session {job.session_id}")
    elif uploads[0].details.get("job_id") != job.id:
        c.add(f"{where}: the session.uploaded event ({uploads[0].seq}) of its session names "
              f"job {uploads[0].details.get('job_id')!r}")
    last = events.outcomes.get(job.id)
    expected = {"succeeded": "job.succeeded", "failed": "job.failed"}.get(job.status)
    if last != expected:
        c.add(f"{where}: status is {job.status}, its last outcome event is "
              f"{last or 'none'}")


def _session(c: _Check, sess: Any, events: _Events) -> None:
    uploads = events.uploads.get(sess.id) or []
    if not uploads:
        c.add(f"session {sess.id}: no session.uploaded event")
    elif uploads[0].after != sess.sha256 or uploads[0].network_id != sess.network_id:
        c.add(f"session {sess.id}: its session.uploaded event ({uploads[0].seq}) names "
              "another SHA-256 or network")


def _missing_subjects(db: Session, c: _Check, events: _Events) -> None:
    for stype, named in events.subjects.items():
        table = Base.metadata.tables.get(SUBJECT_TABLES.get(stype, ""))
        if table is None or "id" not in table.c:
            continue
        ids = list(named)
        found: set[str] = set()
        for i in range(0, len(ids), 500):
            found.update(db.execute(select(table.c.id).where(
                table.c.id.in_(ids[i:i + 500]))).scalars())
        for sid in ids:
            if sid not in found:
                c.add(f"event {named[sid]}: its {stype} {sid} does not exist")


def _rows(db: Session, *cols: Any) -> list:
    return list(db.execute(select(*cols).order_by(cols[0])).all())


def verify_records(db: Session, *, batch: int = 5000) -> tuple[dict[str, int], list[str]]:
    """({record kind: how many were checked}, problems) -- see the module docstring."""
    V = CalibrationVersion
    versions = _rows(db, V.id, V.network_id, V.number, V.status, V.job_id, V.content_sha256,
                     V.created_by, V.reviewed_by, V.reviewed_at, V.review_meaning,
                     V.review_override, V.activated_by, V.activated_at, V.activation_override)
    jobs = _rows(db, Job.id, Job.session_id, Job.status)
    sessions = _rows(db, MeasurementSession.id, MeasurementSession.network_id,
                     MeasurementSession.sha256)
    networks = list(db.execute(select(Network.id).order_by(Network.id)).scalars())
    events = _Events(db, batch)
    c = _Check(audit_settings().record_slack_s)
    for net in networks:
        if net not in events.networks:
            c.add(f"network {net}: no network.created event")
    for sess in sessions:
        _session(c, sess, events)
    for job in jobs:
        _job(c, job, events)
    for v in versions:
        _version(c, v, events.versions.get(v.id, []))
    _missing_subjects(db, c, events)
    counts = {"networks": len(networks), "sessions": len(sessions), "jobs": len(jobs),
              "versions": len(versions)}
    return counts, c.problems

