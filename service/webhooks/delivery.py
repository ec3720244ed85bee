"""Sending deliveries: claim with a lease, sign, POST, record the attempt, schedule a retry.

* due: ``pending`` with ``next_attempt_at <= now``, or ``delivering`` whose lease expired
  (its worker died or hung while sending);
* claim: ``UPDATE webhook_deliveries SET status='delivering', attempts=attempts+1,
  lease_owner=:worker, lease_expires_at=now+stale_after_s WHERE id=:id AND <due>``; only
  the worker whose update hit the row sends this attempt. In the same transaction the
  attempt is logged (``sending``) and an earlier attempt left ``sending`` by a dead worker
  is closed as ``lease_expired``;
* send: outside any transaction, while a :class:`LeaseKeeper` renews the lease every
  ``heartbeat_s``; headers per Standard Webhooks (``webhook-id`` = the delivery id, a fresh
  ``webhook-timestamp`` and its signature on each attempt);
* finish: if the lease is still this attempt's, succeeded (2xx), or pending again after
  :func:`~service.webhooks.settings.retry_delay`, or failed after ``max_attempts``.

A worker killed while sending leaves the delivery ``delivering``; once the lease expires
the next pass sends it again with the same ``webhook-id``: delivery is at least once, and
receivers deduplicate by that id.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from datetime import timedelta

import httpx
from sqlalchemy import and_, or_, select, update
from sqlalchemy.orm import Session
from standardwebhooks import Webhook

import metrology
from service.audit import append_event
from service.db.engine import unit_of_work
from service.db.models import utcnow
from service.db.webhook_models import WebhookAttempt, WebhookDelivery, WebhookSubscription
from service.settings import get_settings
from service.usecases.errors import Conflict
from service.webhooks.settings import retry_delay, webhook_settings

log = logging.getLogger(__name__)
D = WebhookDelivery
_ERROR_CHARS = 500


@dataclass(frozen=True)
class Lease:
    """One claimed attempt: what to send, and the key that proves the claim."""

    delivery_id: str
    worker: str
    attempt: int
    url: str
    secret: str
    body: str


def _due(now):
    return or_(and_(D.status == "pending", D.next_attempt_at <= now),
               and_(D.status == "delivering", D.lease_expires_at < now))


def _owned(lease: Lease):
    return and_(D.id == lease.delivery_id, D.status == "delivering",
                D.lease_owner == lease.worker, D.attempts == lease.attempt)


def due_delivery_ids(limit: int = 20) -> list[str]:
    """Deliveries due now, longest waiting first."""
    with unit_of_work() as db:
        return list(db.execute(select(D.id).where(_due(utcnow()))
                               .order_by(D.next_attempt_at).limit(limit)).scalars())


def claim(delivery_id: str, worker: str) -> Lease | None:
    """Take the next attempt of a due delivery; None if another worker has it, it is not
    due, its subscription was deleted (cancelled) or it ran out of attempts (failed)."""
    lease_s = get_settings().stale_after_s
    with unit_of_work() as db:
        now = utcnow()
        res = db.execute(update(D).where(D.id == delivery_id, _due(now)).values(
            status="delivering", attempts=D.attempts + 1, lease_owner=worker,
            lease_expires_at=now + timedelta(seconds=lease_s))
            .execution_options(synchronize_session=False))
        if res.rowcount != 1:
            return None
        db.execute(update(WebhookAttempt).where(WebhookAttempt.delivery_id == delivery_id,
                                                WebhookAttempt.outcome == "sending")
                   .values(outcome="lease_expired", finished_at=now,
                           error="the sending worker stopped before the attempt finished")
                   .execution_options(synchronize_session=False))
        d = db.get(D, delivery_id)
        sub = db.get(WebhookSubscription, d.subscription_id)
        if sub.deleted_at is not None or d.attempts > d.max_attempts:
            gone = sub.deleted_at is not None
            d.attempts -= 1  # no attempt is made
            _release(d, "cancelled" if gone else "failed",
                     "the webhook was deleted" if gone
                     else f"gave up after {d.max_attempts} attempts")
            return None
        db.add(WebhookAttempt(delivery_id=d.id, number=d.attempts, worker=worker,
                              started_at=now, outcome="sending"))
        return Lease(d.id, worker, d.attempts, sub.url, sub.secret, d.body)


def _release(d: WebhookDelivery, status: str, error: str | None = None) -> None:
    d.status, d.lease_owner, d.lease_expires_at = status, None, None
    d.next_attempt_at = None
    if error is not None:
        d.last_error = error


class LeaseKeeper:
    """Renews a lease every ``heartbeat_s`` from a daemon thread while the attempt runs.

    The thread is not joined on exit: a renewal that comes after :func:`finish` matches no
    row (the delivery is no longer ``delivering`` under this attempt)."""

    def __init__(self, lease: Lease):
        self.lease = lease
        self.done = threading.Event()

    def __enter__(self) -> LeaseKeeper:
        threading.Thread(target=self._keep, daemon=True, name="webhook-lease").start()
        return self

    def __exit__(self, *exc) -> None:
        self.done.set()

    def renew(self) -> None:
        lease_s = get_settings().stale_after_s
        with unit_of_work() as db:
            db.execute(update(D).where(_owned(self.lease))
                       .values(lease_expires_at=utcnow() + timedelta(seconds=lease_s))
                       .execution_options(synchronize_session=False))

    def _keep(self) -> None:
        period = get_settings().heartbeat_s
        while not self.done.wait(period):
            try:
                self.renew()
            except Exception:  # a missed renewal is not fatal; the next one retries
                log.warning("renewing the lease of delivery %s failed",
                            self.lease.delivery_id, exc_info=True)


def signed_headers(lease: Lease) -> dict[str, str]:
    """The Standard Webhooks headers of this attempt (fresh timestamp, its signature)."""
    now = utcnow()
    return {"webhook-id": lease.delivery_id, "webhook-timestamp": str(int(now.timestamp())),
            "webhook-signature": Webhook(lease.secret).sign(lease.delivery_id, now,
                                                            lease.body),
            "content-type": "application/json",
            "user-agent": f"lvmcal-webhooks/{metrology.__version__}"}


def post(lease: Lease) -> tuple[int | None, str | None]:
    """POST the body: (HTTP status or None, error or None); a 2xx has no error."""
    timeout = webhook_settings().timeout_s
    try:
        with httpx.Client(timeout=timeout, follow_redirects=False) as client, \
                client.stream("POST", lease.url, content=lease.body.encode(),
                              headers=signed_headers(lease)) as r:
            if 200 <= r.status_code < 300:
                return r.status_code, None
            head = next(r.iter_bytes(_ERROR_CHARS), b"").decode(errors="replace")
            return r.status_code, f"HTTP {r.status_code}: {head}"[:_ERROR_CHARS]
    except httpx.HTTPError as exc:
        return None, f"{type(exc).__name__}: {exc}"[:_ERROR_CHARS]


def finish(lease: Lease, status_code: int | None, error: str | None) -> str:
    """Record the attempt; succeeded, retry (pending again), failed, or lost (the lease
    was taken over meanwhile: the attempt is logged, the delivery is the other's)."""
    with unit_of_work() as db:
        now = utcnow()
        ok = error is None
        db.execute(update(WebhookAttempt).where(
            WebhookAttempt.delivery_id == lease.delivery_id,
            WebhookAttempt.number == lease.attempt, WebhookAttempt.outcome == "sending")
            .values(outcome="succeeded" if ok else "failed", finished_at=now,
                    status_code=status_code, error=error)
            .execution_options(synchronize_session=False))
        d = db.execute(select(D).where(_owned(lease)).with_for_update()).scalar_one_or_none()
        if d is None:
            return "lost"
        d.last_status_code, d.last_error = status_code, error
        if ok:
            _release(d, "succeeded")
            d.delivered_at = now
            return "succeeded"
        if d.attempts >= d.max_attempts:
            _release(d, "failed")
            return "failed"
        _release(d, "pending")
        d.next_attempt_at = now + timedelta(seconds=retry_delay(d.attempts))
        return "retry"


def deliver(delivery_id: str, worker: str) -> str:
    """Claim and send one attempt of a delivery: succeeded, retry, failed, lost, skipped."""
    lease = claim(delivery_id, worker)
    if lease is None:
        return "skipped"
    with LeaseKeeper(lease):
        status_code, error = post(lease)
    outcome = finish(lease, status_code, error)
    log.info("webhook delivery %s attempt %d: %s%s", delivery_id, lease.attempt, outcome,
             f" ({error})" if error else "")
    return outcome


def deliver_due(worker: str, limit: int | None = None) -> int:
    """Send the due deliveries (up to ``limit``, default the ``batch`` setting); returns
    how many attempts this worker made."""
    ids = due_delivery_ids(limit or webhook_settings().batch)
    return sum(deliver(i, worker) != "skipped" for i in ids)


def redeliver(db: Session, d: WebhookDelivery, actor: str) -> WebhookDelivery:
    """Make a finished delivery (succeeded, failed) due again now, with a fresh budget of
    ``max_attempts`` attempts; the same ``webhook-id`` and body; audited. 409 while it is
    pending or being sent, or when it was cancelled."""
    if d.status not in ("succeeded", "failed"):
        raise Conflict(f"delivery {d.id} is {d.status}; only a succeeded or failed delivery "
                       "can be sent again", field="status", reason="not_finished")
    before = d.status
    d.status, d.next_attempt_at = "pending", utcnow()
    d.max_attempts = d.attempts + webhook_settings().max_attempts
    db.flush()
    append_event(db, actor=actor, action="webhook.redelivery", subject_type="webhook_delivery",
                 subject_id=d.id, network_id=d.network_id,
                 details={"webhook_id": d.subscription_id, "event_type": d.event_type,
                          "from": before, "attempts": d.attempts})
    from service.webhooks.dispatch import request_delivery_after_commit

    request_delivery_after_commit(db)
    return d
