"""Webhooks per network, signed per Standard Webhooks; polling the API stays as it is.

* :mod:`.subscriptions` -- endpoints of a network (URL, event types, ``whsec_`` secret);
* :mod:`.events` -- audit events -> deliveries, written in the transaction of the change
  (a transactional outbox: a state change and its deliveries commit together or not at
  all); payloads are :data:`schemas.webhooks.WebhookEvent`;
* :mod:`.delivery` -- claim with a renewed lease, sign, POST, log the attempt, retry with
  exponential back-off and jitter (:mod:`.settings`);
* :mod:`.dispatch` -- who sends: the embedded report runner polls due deliveries when it
  is idle; in distributed mode a Celery task on the reports queue, requested after each
  commit that enqueued deliveries and by the reconciler while any is due.

The delivery id is the ``webhook-id`` header, stable across retries; delivery is at least
once (a sender killed mid-request leaves it to the next), so receivers deduplicate by it.
"""
