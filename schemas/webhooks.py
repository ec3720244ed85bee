"""Webhooks: subscriptions, the delivery log, and the events a receiver gets.

**What a receiver gets.** An HTTP ``POST`` with ``Content-Type: application/json`` and the
Standard Webhooks headers (https://www.standardwebhooks.com):

* ``webhook-id``: the delivery's id (``msg_...``), the same on every retry: a receiver
  that has processed an id already answers 2xx and does nothing (deliveries are at least
  once; a worker that dies while sending leaves the delivery to be sent again);
* ``webhook-timestamp``: Unix seconds of this attempt;
* ``webhook-signature``: ``v1,<base64 HMAC-SHA256 of "<id>.<timestamp>.<body>">`` keyed
  with the subscription's secret (``whsec_<base64>``), e.g.
  ``standardwebhooks.Webhook(secret).verify(body, headers)``.

The body is a :data:`WebhookEvent`: ``{type, timestamp, data}``; ``timestamp`` is when the
event happened (UTC), ``data`` names what it is about with ids and links (paths relative
to the API's base URL). A 2xx answer ends the delivery; anything else, a connection error
or a timeout is retried with exponential back-off (redirects are not followed).
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal, get_args

from pydantic import BaseModel, Field, HttpUrl, TypeAdapter, UrlConstraints

from schemas.common import MultiLine, Strict
from schemas.jobs import JobError, QaVerdict

EventType = Literal["job.succeeded", "job.failed", "version.created", "version.approved",
                    "version.activated", "drift.flagged"]
EVENT_TYPES: tuple[str, ...] = get_args(EventType)
DeliveryStatus = Literal["pending", "delivering", "succeeded", "failed", "cancelled"]
WebhookUrl = Annotated[HttpUrl, UrlConstraints(max_length=2000)]


# --------------------------------------------------------------------- subscriptions
class WebhookCreate(Strict):
    """A new endpoint of the network."""

    url: WebhookUrl = Field(description="http(s) URL the events are POSTed to.")
    event_types: list[EventType] | None = Field(
        None, min_length=1, max_length=len(EVENT_TYPES),
        description="Only these event types; omitted or null: every type, including types "
        "added later.")
    description: MultiLine | None = Field(None, max_length=500)

    model_config = Strict.model_config | {"json_schema_extra": {"examples": [{
        "url": "https://mes.example.com/lvmcal/events",
        "event_types": ["job.succeeded", "job.failed", "version.activated"],
        "description": "MES cell 7"}]}}


class WebhookOut(BaseModel):
    id: str
    network_id: str
    url: str
    event_types: list[EventType] | None = Field(description="null: every type.")
    description: str | None
    created_by: str
    created_at: datetime
    links: dict[str, str]


class WebhookCreated(WebhookOut):
    secret: str = Field(description="The signing secret (whsec_<base64>): shown this once.")


class WebhookList(BaseModel):
    """A page of a network's webhooks, newest first."""

    items: list[WebhookOut]
    next_cursor: str | None = None


# ------------------------------------------------------------------------- events
class WebhookVersionRef(BaseModel):
    id: str
    number: int


class JobEventData(BaseModel):
    """job.succeeded / job.failed: a job finished."""

    job_id: str
    network_id: str
    kind: str
    status: Literal["succeeded", "failed"]
    attempt: int | None = Field(description="The attempt that finished the job.")
    qa_verdict: QaVerdict | None = Field(description="The QA verdict; 'fail' for a failed job.")
    error: JobError | None = Field(description="Why a failed job failed.")
    created_version: WebhookVersionRef | None = Field(
        description="Calibration jobs: the version the job created.")
    audit_seq: int = Field(description="The audit event this event reports.")
    links: dict[str, str]


class VersionEventData(BaseModel):
    """version.created / approved / activated: a calibration version's life cycle."""

    version_id: str
    network_id: str
    number: int
    kind: str
    status: str = Field(description="The version's status after the event.")
    qa_verdict: QaVerdict | None
    job_id: str | None = Field(description="The job that produced the version.")
    actor: str = Field(description="Who created, approved or activated it.")
    override: str | None = Field(
        None, description="The reviewer's written reason when the QA verdict was not pass.")
    supersedes: int | None = Field(None, description="version.activated: the number of "
                                   "the version that was active before (now superseded).")
    audit_seq: int
    links: dict[str, str]


class DriftStation(BaseModel):
    station: str
    mahalanobis: float | None
    dof: int | None
    p_value: float | None
    critical_value: float | None
    distance: float | None = Field(None, description="|movement| (mm).")
    u_distance: float | None = Field(None, description="Its standard uncertainty (mm).")


class DriftEventData(BaseModel):
    """drift.flagged: a new version's stations moved significantly since the previous
    version of the same kind (the test of ``GET .../versions/diff`` with its defaults)."""

    network_id: str
    version_id: str
    number: int
    previous_version_id: str
    previous_number: int
    flagged_stations: list[str]
    stations: list[DriftStation] = Field(description="The flagged stations' tests.")
    alpha: float
    correction: str
    audit_seq: int = Field(description="The version.created audit event.")
    links: dict[str, str]


class JobEvent(BaseModel):
    type: Literal["job.succeeded", "job.failed"]
    timestamp: datetime
    data: JobEventData


class VersionEvent(BaseModel):
    type: Literal["version.created", "version.approved", "version.activated"]
    timestamp: datetime
    data: VersionEventData


class DriftEvent(BaseModel):
    type: Literal["drift.flagged"]
    timestamp: datetime
    data: DriftEventData


WebhookEvent = Annotated[JobEvent | VersionEvent | DriftEvent, Field(discriminator="type")]
EVENT_ADAPTER: TypeAdapter = TypeAdapter(WebhookEvent)


# ------------------------------------------------------------------- delivery log
class DeliveryAttemptOut(BaseModel):
    number: int
    worker: str
    started_at: datetime
    finished_at: datetime | None
    outcome: Literal["sending", "succeeded", "failed", "lease_expired"] = Field(
        description="lease_expired: the worker stopped while sending (the receiver may "
        "have got it: same webhook-id).")
    status_code: int | None
    error: str | None


class DeliveryOut(BaseModel):
    id: str = Field(description="The webhook-id header, the same on every attempt.")
    subscription_id: str
    network_id: str
    event_type: EventType
    status: DeliveryStatus
    attempts: int
    max_attempts: int
    next_attempt_at: datetime | None = Field(description="When a pending delivery is due.")
    last_status_code: int | None
    last_error: str | None
    delivered_at: datetime | None
    created_at: datetime
    payload: WebhookEvent = Field(description="The body as sent (signed byte for byte).")
    attempt_log: list[DeliveryAttemptOut]
    links: dict[str, str]


class DeliveryList(BaseModel):
    """A page of a webhook's deliveries, newest first."""

    items: list[DeliveryOut]
    next_cursor: str | None = None
