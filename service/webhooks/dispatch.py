"""Asking the workers to send due deliveries (distributed mode; best effort).

Embedded: the report runner polls for due deliveries whenever it is idle, nothing to send.
Distributed: a ``lvmcal.deliver_webhooks`` task on the reports queue sends the due ones.
It is requested right after a transaction that enqueued deliveries commits, and by the
reconciler (:func:`reconcile`) while any delivery is due -- a retry whose back-off ran
out, or one whose sender died (its lease expired). Duplicate requests are harmless: a
delivery is claimed by a conditional update.
"""

from __future__ import annotations

import logging

from sqlalchemy import event
from sqlalchemy.orm import Session

from service.settings import get_settings

log = logging.getLogger(__name__)
TASK_NAME = "lvmcal.deliver_webhooks"
_PENDING = "lvmcal.webhooks.request_after_commit"


def request_delivery() -> None:
    """Distributed: send one ``lvmcal.deliver_webhooks`` task; errors are only logged."""
    if not get_settings().distributed:
        return
    try:
        from workers.celery_app import get_publisher

        get_publisher().send_task(TASK_NAME, retry=False)  # bounded, no retry
    except Exception:
        log.warning("could not request webhook deliveries; the reconciler will",
                    exc_info=True)


def request_delivery_after_commit(db: Session) -> None:
    """Call :func:`request_delivery` once when ``db``'s transaction commits (never if it
    rolls back: the deliveries are gone with it)."""
    if get_settings().distributed:
        db.info[_PENDING] = True


@event.listens_for(Session, "after_commit")
def _committed(session: Session) -> None:
    if session.info.pop(_PENDING, False):
        request_delivery()


@event.listens_for(Session, "after_rollback")
def _rolled_back(session: Session) -> None:
    session.info.pop(_PENDING, None)


def reconcile() -> bool:
    """One reconciler step: request a delivery pass if any delivery is due."""
    from service.webhooks.delivery import due_delivery_ids

    if get_settings().distributed and due_delivery_ids(limit=1):
        request_delivery()
        return True
    return False
