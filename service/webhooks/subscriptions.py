"""Subscriptions of a network and their delivery log. Callers own the transaction and have
resolved the network for the caller's site (:func:`service.usecases.scope.visible_network`).

Creating and deleting a subscription are audit events of its network (``webhook.created``
/ ``webhook.deleted``); they record the endpoint's origin only (scheme, host, port), never
its path, query or secret.
"""

from __future__ import annotations

import base64
import secrets
from datetime import datetime
from urllib.parse import urlsplit

from sqlalchemy import and_, or_, select, update
from sqlalchemy.orm import Session

from schemas.webhooks import EVENT_TYPES
from service.audit import append_event
from service.db.models import utcnow
from service.db.webhook_models import WebhookAttempt, WebhookDelivery, WebhookSubscription
from service.usecases.errors import NotFound

S, D = WebhookSubscription, WebhookDelivery
SECRET_BYTES = 32


def new_secret() -> str:
    """A Standard Webhooks secret: ``whsec_`` + base64 of 32 random bytes."""
    return "whsec_" + base64.b64encode(secrets.token_bytes(SECRET_BYTES)).decode()


def _origin(url: str) -> str:
    parts = urlsplit(url)
    return f"{parts.scheme}://{parts.hostname}" + (f":{parts.port}" if parts.port else "")


def create_subscription(db: Session, network_id: str, *, url: str,
                        event_types: list[str] | None, description: str | None,
                        actor: str) -> WebhookSubscription:
    """A new subscription with a fresh secret (``row.secret``: show it once)."""
    types = None if event_types is None else [t for t in EVENT_TYPES if t in event_types]
    row = S(network_id=network_id, url=url, event_types=types, description=description,
            secret=new_secret(), created_by=actor, created_at=utcnow())
    db.add(row)
    db.flush()
    append_event(db, actor=actor, action="webhook.created", subject_type="webhook",
                 subject_id=row.id, network_id=network_id,
                 details={"origin": _origin(url), "event_types": types})
    return row


def get_subscription(db: Session, network_id: str, subscription_id: str) -> WebhookSubscription:
    """The network's subscription (404 if unknown, deleted or another network's)."""
    row = db.get(S, subscription_id)
    if row is None or row.network_id != network_id or row.deleted_at is not None:
        raise NotFound(f"webhook {subscription_id!r} not found")
    return row


def list_subscriptions(db: Session, network_id: str, *, limit: int,
                       after: tuple[datetime, str] | None) -> list[WebhookSubscription]:
    """The network's subscriptions, newest first, after the (created_at, id) ``after``."""
    stmt = (select(S).where(S.network_id == network_id, S.deleted_at.is_(None))
            .order_by(S.created_at.desc(), S.id.desc()).limit(limit))
    return list(db.execute(_after(stmt, S, after)).scalars())


def delete_subscription(db: Session, network_id: str, subscription_id: str,
                        actor: str) -> None:
    """Stop sending to the endpoint: deleted, and its pending deliveries cancelled (one
    being sent finishes its attempt)."""
    row = get_subscription(db, network_id, subscription_id)
    row.deleted_at, row.deleted_by = utcnow(), actor
    db.execute(update(D).where(D.subscription_id == row.id, D.status == "pending")
               .values(status="cancelled", next_attempt_at=None,
                       last_error="the webhook was deleted")
               .execution_options(synchronize_session=False))
    append_event(db, actor=actor, action="webhook.deleted", subject_type="webhook",
                 subject_id=row.id, network_id=network_id, details={"origin": _origin(row.url)})


def _after(stmt, table, after: tuple[datetime, str] | None):
    if after is None:
        return stmt
    at, last_id = after
    return stmt.where(or_(table.created_at < at, and_(table.created_at == at,
                                                      table.id < last_id)))


def list_deliveries(db: Session, subscription_id: str, *, limit: int, status: str | None,
                    after: tuple[datetime, str] | None) -> list[WebhookDelivery]:
    """A subscription's deliveries, newest first, after the (created_at, id) ``after``."""
    stmt = (select(D).where(D.subscription_id == subscription_id)
            .order_by(D.created_at.desc(), D.id.desc()).limit(limit))
    if status:
        stmt = stmt.where(D.status == status)
    return list(db.execute(_after(stmt, D, after)).scalars())


def get_delivery(db: Session, subscription_id: str, delivery_id: str) -> WebhookDelivery:
    d = db.get(D, delivery_id)
    if d is None or d.subscription_id != subscription_id:
        raise NotFound(f"delivery {delivery_id!r} not found")
    return d


def attempts_of(db: Session, delivery_ids: list[str]) -> dict[str, list[WebhookAttempt]]:
    """The attempts of each delivery, in order (one query)."""
    out: dict[str, list[WebhookAttempt]] = {i: [] for i in delivery_ids}
    if delivery_ids:
        for a in db.execute(select(WebhookAttempt).where(
                WebhookAttempt.delivery_id.in_(delivery_ids))
                .order_by(WebhookAttempt.delivery_id, WebhookAttempt.number)).scalars():
            out[a.delivery_id].append(a)
    return out
