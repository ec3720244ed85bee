"""The calibration record a person can file: one self-contained JSON document per version.

It carries everything the version is (parameters, full covariance, datum, statistics,
provenance), its review and activation signatures, the audit events about the version, its
producing job and its input sessions (each with its chain hash), the result of re-checking
the version's own hashes and of its events' links, and the audit chain's head as of the
record's newest event.

``record_sha256`` is the SHA-256 of the canonical JSON of the record without that field and
without ``generated_at`` (the only part that changes from one export to the next): it is
the record's HTTP ETag, and it changes only when the record does -- a transition of the
version, a new event about it, its job or its sessions, a stored or refreshed document, or
a change of the network's tolerances or instruments -- never because unrelated events
were appended to the chain.

Verification cost: the record re-hashes only its own events (with the audit key: keyed
links, no downgrade to a SHA-256 link) and checks that each is linked into the chain (its
predecessor's stored hash, its successor's link back, or the chain's head) -- a few rows,
however long the chain (:func:`verify_events`). The whole chain, its checkpoints and the
records' agreement with their events are verified by ``GET /v1/audit/verify``
(:func:`service.audit.verify_chain`).
"""

from __future__ import annotations

import hashlib
import json
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit import link_kind, load_key
from service.audit.chain import GENESIS, KEYED, MISMATCH, UNCHECKED, UNKEYED
from service.audit.checkpoint import report_head
from service.db.models import (
    Artifact,
    AuditEvent,
    CalibrationVersion,
    Job,
    MeasurementSession,
    Network,
    utcnow,
)
from service.registry.events import chain_head, event_dict, events_about
from service.registry.versions import (
    get_version,
    load_covariance,
    state_hash,
    verify_content,
    versions_with_covariance,
)

RECORD_TYPE = "lvmcal.calibration-record"
RECORD_SCHEMA = 1


def _default(o: Any) -> Any:
    if isinstance(o, datetime):
        return o.isoformat()
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def canonical(body: dict[str, Any]) -> str:
    """Canonical JSON (sorted keys, no spaces, datetimes as ISO 8601)."""
    return json.dumps(body, sort_keys=True, separators=(",", ":"), default=_default)


def version_record(db: Session, network_id: str, number: int, *,
                   verify_log: bool = True) -> dict[str, Any]:
    """The full record of version ``number`` (see module docstring)."""
    v = get_version(db, network_id, number, covariance=True)
    net = db.get(Network, network_id)
    job = db.get(Job, v.job_id) if v.job_id else None
    cov = load_covariance(v)
    session_ids = [i.get("session_id") for i in v.inputs]
    events = events_about(db, [v.id, job.id if job else None, *session_ids])
    newest = events[-1] if events else None
    chain = verify_events(db, events) if verify_log else None
    record: dict[str, Any] = {
        "record_type": RECORD_TYPE, "schema_version": RECORD_SCHEMA, "generated_at": utcnow(),
        "network": {"id": net.id, "name": net.name, "kind": net.kind,
                    "instruments": net.instruments, "tolerances": net.tolerances},
        "version": {
            "id": v.id, "number": v.number, "kind": v.kind, "status": v.status,
            "content_sha256": v.content_sha256, "state_sha256": state_hash(v),
            "parameters": v.parameters, "parameter_names": v.parameter_names,
            "datum": v.datum, "variance_factor": v.variance_factor, "dof": v.dof,
            "residual_stats": v.residual_stats, "inputs": v.inputs, "solver": v.solver,
            "qa_verdict": v.qa_verdict, "qa": v.qa,
            "created_by": v.created_by, "created_at": v.created_at,
        },
        "covariance": {"parameter_names": v.parameter_names, "shape": v.covariance_shape,
                       "dtype": v.covariance_dtype, "sha256": v.covariance_sha256,
                       "matrix": cov.tolist()},
        "approval": None if v.reviewed_by is None else {
            "approved_by": v.reviewed_by, "approved_at": v.reviewed_at,
            "meaning": v.review_meaning, "override": v.review_override},
        "activation": None if v.activated_by is None else {
            "activated_by": v.activated_by, "activated_at": v.activated_at,
            "override": v.activation_override},
        "last_status_change": {"status": v.status, "by": v.status_changed_by,
                               "at": v.status_changed_at, "reason": v.status_reason},
        "job": None if job is None else {
            "id": job.id, "kind": job.kind, "status": job.status, "created_by": job.created_by,
            "created_at": job.created_at, "started_at": job.started_at,
            "finished_at": job.finished_at, "worker": job.worker},
        "integrity": {"content_problems": verify_content(v)},
        "documents": [{"name": a.name, "media_type": a.media_type, "sha256": a.sha256,
                       "href": f"/v1/networks/{network_id}/versions/{number}/{a.name}"}
                      for a in version_artifacts(db, v.id)],
        "audit": {"events": [event_dict(e) for e in events],
                  # the chain's head right after the record's newest event
                  "chain_head": None if newest is None else {
                      "seq": newest.seq, "hash": newest.hash, "at": newest.at},
                  "verification": chain},
    }
    record["record_sha256"] = record_hash(record)
    return record


#: record fields outside ``record_sha256`` (the hash itself and the export time)
UNHASHED = ("record_sha256", "generated_at")


def record_hash(record: dict[str, Any]) -> str:
    """SHA-256 of the canonical JSON of a record without :data:`UNHASHED` fields."""
    body = {k: val for k, val in record.items() if k not in UNHASHED}
    return hashlib.sha256(canonical(body).encode()).hexdigest()


def verify_events(db: Session, events: list[AuditEvent]) -> dict[str, Any]:
    """Re-hash ``events`` (a record's own, in chain order) and check their links into the
    chain, with the configured audit key (:func:`service.audit.link_kind`):

    * each event's hash is its keyed (HMAC) link, or its SHA-256 link -- and then not right
      after a keyed event (a downgrade: a forgery);
    * its ``prev_hash`` is the stored hash of event seq - 1 (the genesis hash for seq 1);
    * event seq + 1 links back to its hash, or, for the chain's last event, the head row
      names it.

    Reads only the neighbours' (seq, prev_hash, hash) and re-hashes only ``events`` (and
    the predecessor of an unkeyed one), however long the chain. The result does not depend
    on events appended later (the head check becomes the successor check), so the record
    stays the same. What it cannot see -- another event changed, a whole tail rewritten --
    the full verification (``GET /v1/audit/verify``, with the checkpoints) does."""
    problems: list[str] = []
    key = load_key()
    own = {int(e.seq) for e in events}
    wanted = {s for e in events for s in (int(e.seq) - 1, int(e.seq) + 1)
              if s >= 1 and s not in own}
    rows = {int(s): (p, h) for s, p, h in db.execute(
        select(AuditEvent.seq, AuditEvent.prev_hash, AuditEvent.hash)
        .where(AuditEvent.seq.in_(sorted(wanted))))} if wanted else {}
    rows.update({int(e.seq): (e.prev_hash, e.hash) for e in events})
    kinds = {int(e.seq): link_kind(e, key) for e in events}
    head = chain_head(db) if events else None
    for ev in events:
        seq = int(ev.seq)
        kind = kinds[seq]
        if kind == MISMATCH:
            problems.append(f"event {seq}: content does not match its hash")
        elif kind == UNCHECKED:
            problems.append(f"event {seq}: not a SHA-256 link; its MAC cannot be checked "
                            "without the audit key")
        elif kind == UNKEYED and key is not None and seq > 1:
            before = kinds.get(seq - 1)
            if before is None and (prev_ev := db.get(AuditEvent, seq - 1)) is not None:
                before = link_kind(prev_ev, key)
            if before == KEYED:
                problems.append(f"event {seq}: unkeyed SHA-256 link after a keyed event: "
                                "a forgery")
        prev = GENESIS if seq == 1 else (rows.get(seq - 1) or (None, None))[1]
        if prev is None:
            problems.append(f"event {seq - 1} (before event {seq}) is missing")
        elif ev.prev_hash != prev:
            problems.append(f"event {seq}: link to the previous event is broken")
        nxt = rows.get(seq + 1)
        if nxt is not None:
            if nxt[0] != ev.hash:
                problems.append(f"event {seq + 1}: link to event {seq} is broken")
        elif head.seq != seq or head.hash != ev.hash:
            problems.append(f"event {seq + 1} (after event {seq}) is missing"
                            if head.seq > seq else
                            f"chain head says event {head.seq} ({head.hash[:12]}...), "
                            f"not event {seq}")
    return {"scope": "the record's events and their links into the chain",
            "valid": not problems, "events": len(events), "problems": problems[:50],
            "keyed": key is not None, "full_verification": "/v1/audit/verify"}


# ------------------------------------------------------------------ readable documents


def version_dict(v: CalibrationVersion, *, covariance: bool = True) -> dict[str, Any]:
    """A version's fields as a plain dict (what the report renderer takes), with its
    life-cycle state (status, approval, activation, overrides)."""
    out = {"id": v.id, "network_id": v.network_id, "number": v.number, "status": v.status,
           "kind": v.kind, "parameters": v.parameters, "parameter_names": v.parameter_names,
           "datum": v.datum, "variance_factor": v.variance_factor, "dof": v.dof,
           "residual_stats": v.residual_stats, "inputs": v.inputs, "solver": v.solver,
           "content_sha256": v.content_sha256, "job_id": v.job_id,
           "created_at": v.created_at.isoformat() if v.created_at else None,
           "qa_verdict": v.qa_verdict, "qa": v.qa, **lifecycle_fields(v)}
    if covariance:
        out["covariance"] = load_covariance(v)
    return out


def lifecycle_fields(v: CalibrationVersion) -> dict[str, Any]:
    """The mutable life-cycle columns of a version (what 'Record state' prints)."""
    return {"status": v.status, "state_sha256": state_hash(v), "qa_verdict": v.qa_verdict,
            "created_by": v.created_by, "created_at": v.created_at,
            "reviewed_by": v.reviewed_by, "reviewed_at": v.reviewed_at,
            "review_meaning": v.review_meaning, "review_override": v.review_override,
            "activated_by": v.activated_by, "activated_at": v.activated_at,
            "activation_override": v.activation_override,
            "status_changed_by": v.status_changed_by, "status_changed_at": v.status_changed_at,
            "status_reason": v.status_reason}


def current_state(v: CalibrationVersion) -> dict[str, Any]:
    """The version record's state now, as reports print it (:class:`VersionState`)."""
    from service.reports.checks.versions import version_state

    return version_state(lifecycle_fields(v))


def version_artifacts(db: Session, version_id: str) -> list[Artifact]:
    """Documents stored with a version (report.html / .pdf / .json), by name."""
    return list(db.execute(select(Artifact).where(Artifact.calibration_version_id == version_id)
                           .order_by(Artifact.name)).scalars())


def _session_meta(db: Session, ref: dict[str, Any]) -> dict[str, Any]:
    """An input session as the renderer names it (id, sha256, operator, times)."""
    sess = db.get(MeasurementSession, ref.get("session_id")) if ref.get("session_id") else None
    return {**ref, "id": ref.get("session_id"),
            "operator": sess.operator if sess else None,
            "measured_at": sess.measured_at.isoformat() if sess and sess.measured_at else None,
            "uploaded_by": sess.uploaded_by if sess else None}


def version_report_inputs(db: Session, v: CalibrationVersion) -> dict[str, Any]:
    """Everything :func:`service.reports.render_version_report` needs, read from the db."""
    history = [version_dict(h) for h in versions_with_covariance(db, v.network_id)
               if h.kind == v.kind and h.number <= v.number]
    net = db.get(Network, v.network_id)
    this = version_dict(v)
    this["inputs"] = [_session_meta(db, i) for i in v.inputs]
    return {"version": this, "history": history,
            "network": {"id": net.id, "name": net.name, "kind": net.kind,
                        "tolerances": net.tolerances, "instruments": net.instruments},
            "audit": report_head(db)}


def versions_missing_reports(db: Session, older_than: datetime, limit: int = 10) -> list[str]:
    """Ids of versions created before ``older_than`` with no stored report (their worker
    died between committing the version and rendering its report)."""
    has = select(Artifact.calibration_version_id).where(
        Artifact.calibration_version_id.is_not(None))
    stmt = (select(CalibrationVersion.id).where(CalibrationVersion.id.not_in(has),
                                                CalibrationVersion.created_at < older_than)
            .order_by(CalibrationVersion.created_at).limit(limit))
    return list(db.execute(stmt).scalars())


def versions_with_stale_reports(db: Session, limit: int = 10) -> list[str]:
    """Ids of versions whose stored documents were rendered for an earlier life-cycle state
    (approved, activated, superseded ... since): their 'Record state' must be refreshed."""
    stmt = (select(CalibrationVersion.id).join(
        Artifact, Artifact.calibration_version_id == CalibrationVersion.id)
        .where(Artifact.version_state_at.is_distinct_from(CalibrationVersion.status_changed_at))
        .group_by(CalibrationVersion.id).order_by(CalibrationVersion.id).limit(limit))
    return list(db.execute(stmt).scalars())


def is_stale(v: CalibrationVersion, art: Artifact) -> bool:
    """Whether a stored version document predates the version's current state."""
    return art.version_state_at != v.status_changed_at


def current_document(v: CalibrationVersion, art: Artifact) -> bytes | None:
    """A stored JSON / HTML version document with the record's current state put in
    (cheap: no figure, no PDF); None if it cannot be patched (PDF, or an HTML rendered
    before the state section existed) -- :func:`refresh_version_documents` then."""
    if not is_stale(v, art):
        return art.content
    state = current_state(v)
    if art.name == "report.json":
        report = json.loads(art.content)
        report["lifecycle"] = state
        return json.dumps(report, ensure_ascii=False, indent=1).encode()
    if art.name == "report.html":
        from service.reports.render import splice_state

        html = splice_state(art.content.decode(), state)
        return html.encode() if html is not None else None
    return None


def store_version_documents(version_id: str) -> int:
    """Render and store a version's report artifacts once (idempotent); refresh them when
    the version's life-cycle state moved since they were rendered. Returns how many
    documents were written.

    Reads, renders and writes in separate steps so no database lock is held while rendering.
    """
    from service.db.engine import unit_of_work
    from service.reports import render_version_report

    with unit_of_work() as db:
        stored = bool(version_artifacts(db, version_id))
        if not stored:
            v = db.get(CalibrationVersion, version_id)
            state_at = v.status_changed_at
            inputs = version_report_inputs(db, v)
    if stored:
        return refresh_version_documents(version_id)
    _report, artifacts = render_version_report(**inputs)
    with unit_of_work() as db:
        if version_artifacts(db, version_id):  # another worker was quicker
            return 0
        for name, media_type, content in artifacts:
            db.add(Artifact(calibration_version_id=version_id, name=name,
                            media_type=media_type, content=content,
                            sha256=hashlib.sha256(content).hexdigest(),
                            version_state_at=state_at))
    return len(artifacts)


def refresh_version_documents(version_id: str, db: Session | None = None) -> int:
    """Bring a version's stored documents to its current life-cycle state: JSON and HTML
    get the new 'Record state' (the figures and checks are kept), the PDF is rendered again
    from that HTML. Idempotent; returns how many documents were rewritten.

    With ``db`` (a request's session) its transaction is committed before rendering, so no
    lock is held while the PDF is drawn; it is used again for the write.
    """
    from contextlib import nullcontext

    from service.db.engine import unit_of_work
    from service.reports.pdf import html_to_pdf, pdf_enabled

    def session():
        return nullcontext(db) if db is not None else unit_of_work()

    with session() as s:
        v = s.get(CalibrationVersion, version_id)
        arts = {a.name: a for a in _with_content(s, version_id)}
        if not any(is_stale(v, a) for a in arts.values()):
            return 0
        state_at = v.status_changed_at
        new: dict[str, bytes] = {}
        for name in ("report.json", "report.html"):
            if name in arts and (doc := current_document(v, arts[name])) is not None:
                new[name] = doc
        full = "report.html" in arts and "report.html" not in new
        inputs = version_report_inputs(s, v) if full else None
        want_pdf = "report.pdf" in arts or pdf_enabled()
    if db is not None:
        db.commit()
    if full:  # an old document without the state section: render the whole report again
        from service.reports import render_version_report

        _report, artifacts = render_version_report(**inputs)
        new = {name: content for name, _t, content in artifacts}
    elif want_pdf and "report.html" in new:
        try:
            new["report.pdf"] = html_to_pdf(new["report.html"].decode())
        except Exception:  # the JSON / HTML are still refreshed; the PDF stays stale
            import logging

            logging.getLogger(__name__).exception("PDF of version %s failed", version_id)
    written = 0
    with session() as s:
        v = s.execute(select(CalibrationVersion).where(CalibrationVersion.id == version_id)
                      .with_for_update().execution_options(populate_existing=True)).scalar_one()
        if v.status_changed_at != state_at:  # moved again meanwhile: the next pass renders
            return 0
        arts = {a.name: a for a in _with_content(s, version_id)}
        for name, content in new.items():
            a = arts.get(name)
            if a is None:
                a = Artifact(calibration_version_id=version_id, name=name,
                             media_type=_MEDIA.get(name, "application/octet-stream"),
                             content=b"", sha256="")
                s.add(a)
            elif not is_stale(v, a):
                continue
            a.content, a.sha256 = content, hashlib.sha256(content).hexdigest()
            a.version_state_at = state_at
            written += 1
        s.flush()
    return written


_MEDIA = {"report.json": "application/json", "report.html": "text/html; charset=utf-8",
          "report.pdf": "application/pdf"}


def _with_content(db: Session, version_id: str) -> list[Artifact]:
    from sqlalchemy.orm import undefer

    return list(db.execute(select(Artifact).options(undefer(Artifact.content))
                           .where(Artifact.calibration_version_id == version_id)
                           .execution_options(populate_existing=True)).scalars())
