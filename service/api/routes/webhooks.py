"""Webhooks of a network (admin): subscribe, list, delete; the delivery log; redeliver.

Every route resolves the network for the caller's site first (another site's: 404). The
secret is returned once, by the creation. Payloads and headers: :mod:`schemas.webhooks`.
"""

from __future__ import annotations

import json
from datetime import datetime

from fastapi import APIRouter, Depends, Query, Response, status
from sqlalchemy.orm import Session

from schemas.webhooks import (
    DeliveryAttemptOut,
    DeliveryList,
    DeliveryOut,
    DeliveryStatus,
    WebhookCreate,
    WebhookCreated,
    WebhookList,
    WebhookOut,
)
from service.api.deps import db_session
from service.api.scoping import network_in_site
from service.db.webhook_models import WebhookAttempt, WebhookDelivery, WebhookSubscription
from service.security import Actor, requires
from service.usecases.pagination import Cursor, decode_cursor, encode_cursor
from service.usecases.scope import visible_network
from service.webhooks import subscriptions as subs
from service.webhooks.delivery import redeliver

# the network must be of the caller's site before anything else (404, whatever the body)
router = APIRouter(prefix="/networks/{network_id}/webhooks", tags=["webhooks"],
                   dependencies=[Depends(network_in_site)])
_ERRORS = {404: {"description": "Unknown network (or another site's), webhook or delivery"}}


def webhook_out(row: WebhookSubscription) -> WebhookOut:
    base = f"/v1/networks/{row.network_id}/webhooks/{row.id}"
    return WebhookOut(id=row.id, network_id=row.network_id, url=row.url,
                      event_types=row.event_types, description=row.description,
                      created_by=row.created_by, created_at=row.created_at,
                      links={"self": base, "deliveries": f"{base}/deliveries"})


def delivery_out(d: WebhookDelivery, attempts: list[WebhookAttempt]) -> DeliveryOut:
    base = f"/v1/networks/{d.network_id}/webhooks/{d.subscription_id}/deliveries/{d.id}"
    return DeliveryOut(
        id=d.id, subscription_id=d.subscription_id, network_id=d.network_id,
        event_type=d.event_type, status=d.status, attempts=d.attempts,
        max_attempts=d.max_attempts, next_attempt_at=d.next_attempt_at,
        last_status_code=d.last_status_code, last_error=d.last_error,
        delivered_at=d.delivered_at, created_at=d.created_at, payload=json.loads(d.body),
        attempt_log=[DeliveryAttemptOut(number=a.number, worker=a.worker,
                                        started_at=a.started_at, finished_at=a.finished_at,
                                        outcome=a.outcome, status_code=a.status_code,
                                        error=a.error) for a in attempts],
        links={"self": base, "redeliver": f"{base}/redeliver"})


def _delivery(db: Session, actor: Actor, network_id: str, webhook_id: str,
              delivery_id: str) -> WebhookDelivery:
    visible_network(db, network_id, actor.site)
    return subs.get_delivery(db, subs.get_subscription(db, network_id, webhook_id).id,
                             delivery_id)


def _page_cursor(rows, limit: int) -> str | None:
    return encode_cursor(rows[-1].created_at, rows[-1].id) if len(rows) == limit else None


@router.post("", status_code=status.HTTP_201_CREATED, response_model=WebhookCreated,
             summary="Subscribe an endpoint to the network's events (admin); the signing "
             "secret is shown only now", responses=_ERRORS)
def create_webhook(network_id: str, body: WebhookCreate, response: Response,
                   db: Session = Depends(db_session),
                   actor: Actor = Depends(requires("admin"))) -> WebhookCreated:
    visible_network(db, network_id, actor.site)
    row = subs.create_subscription(db, network_id, url=str(body.url),
                                   event_types=body.event_types,
                                   description=body.description, actor=actor.name)
    db.commit()
    response.headers["Location"] = f"/v1/networks/{network_id}/webhooks/{row.id}"
    response.headers["Cache-Control"] = "no-store"
    return WebhookCreated(**webhook_out(row).model_dump(), secret=row.secret)


@router.get("", response_model=WebhookList, responses=_ERRORS,
            summary="The network's webhooks, newest first (admin)")
def list_webhooks(network_id: str, limit: int = Query(50, ge=1, le=500), cursor: Cursor = None,
                  db: Session = Depends(db_session),
                  actor: Actor = Depends(requires("admin"))) -> WebhookList:
    visible_network(db, network_id, actor.site)
    rows = subs.list_subscriptions(db, network_id, limit=limit,
                                   after=decode_cursor(cursor, datetime, str))
    return WebhookList(items=[webhook_out(r) for r in rows], next_cursor=_page_cursor(rows, limit))


@router.get("/{webhook_id}", response_model=WebhookOut, responses=_ERRORS,
            summary="A webhook (admin; never its secret)")
def get_webhook(network_id: str, webhook_id: str, db: Session = Depends(db_session),
                actor: Actor = Depends(requires("admin"))) -> WebhookOut:
    visible_network(db, network_id, actor.site)
    return webhook_out(subs.get_subscription(db, network_id, webhook_id))


@router.delete("/{webhook_id}", status_code=status.HTTP_204_NO_CONTENT, responses=_ERRORS,
               summary="Delete a webhook (admin): nothing more is sent to it")
def delete_webhook(network_id: str, webhook_id: str, db: Session = Depends(db_session),
                   actor: Actor = Depends(requires("admin"))) -> Response:
    visible_network(db, network_id, actor.site)
    subs.delete_subscription(db, network_id, webhook_id, actor.name)
    db.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{webhook_id}/deliveries", response_model=DeliveryList, responses=_ERRORS,
            summary="A webhook's delivery log, newest first, with every attempt (admin)")
def list_webhook_deliveries(network_id: str, webhook_id: str,
                            status_: DeliveryStatus | None = Query(None, alias="status"),
                            limit: int = Query(50, ge=1, le=500), cursor: Cursor = None,
                            db: Session = Depends(db_session),
                            actor: Actor = Depends(requires("admin"))) -> DeliveryList:
    visible_network(db, network_id, actor.site)
    sub = subs.get_subscription(db, network_id, webhook_id)
    rows = subs.list_deliveries(db, sub.id, limit=limit, status=status_,
                                after=decode_cursor(cursor, datetime, str))
    attempts = subs.attempts_of(db, [d.id for d in rows])
    return DeliveryList(items=[delivery_out(d, attempts[d.id]) for d in rows],
                        next_cursor=_page_cursor(rows, limit))


@router.get("/{webhook_id}/deliveries/{delivery_id}", response_model=DeliveryOut,
            responses=_ERRORS, summary="One delivery with its attempts (admin)")
def get_webhook_delivery(network_id: str, webhook_id: str, delivery_id: str,
                         db: Session = Depends(db_session),
                         actor: Actor = Depends(requires("admin"))) -> DeliveryOut:
    d = _delivery(db, actor, network_id, webhook_id, delivery_id)
    return delivery_out(d, subs.attempts_of(db, [d.id])[d.id])


@router.post("/{webhook_id}/deliveries/{delivery_id}/redeliver",
             status_code=status.HTTP_202_ACCEPTED, response_model=DeliveryOut,
             summary="Send a finished delivery again, same webhook-id (admin)",
             responses={**_ERRORS, 409: {"description": "The delivery is still pending or "
                                         "being sent, or was cancelled"}})
def redeliver_webhook_delivery(network_id: str, webhook_id: str, delivery_id: str,
                               db: Session = Depends(db_session),
                               actor: Actor = Depends(requires("admin"))) -> DeliveryOut:
    d = _delivery(db, actor, network_id, webhook_id, delivery_id)
    redeliver(db, d, actor.name)
    db.commit()
    return delivery_out(d, subs.attempts_of(db, [d.id])[d.id])
