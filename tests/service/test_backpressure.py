"""Back-pressure: while too many jobs wait, uploads answer 503 queue_full with Retry-After
and nothing is stored; once the queue drains they are accepted again."""

from __future__ import annotations

import numpy as np
from sqlalchemy import func, select

from service.db.engine import unit_of_work
from service.db.models import Job, MeasurementSession
from service.settings import get_settings
from service.usecases.jobs import execute_job
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _session(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    stations, home, targets = selfcal_truth(rng)
    lengths = relative_lengths(stations, home, targets, 0.001, rng)
    return selfcal_upload("cell-1", lengths, 0.001, nominal=stations)


def _count(model) -> int:
    with unit_of_work() as db:
        return db.execute(select(func.count()).select_from(model)).scalar_one()


def test_uploads_are_refused_while_the_queue_is_full(client, network, monkeypatch):
    monkeypatch.setenv("LVMCAL_MAX_QUEUED_JOBS", "2")
    get_settings.cache_clear()
    jobs = [client.post("/v1/sessions", json=_session(s)).json()["job"]["id"] for s in (1, 2)]
    r = client.post("/v1/sessions", json=_session(3))
    assert r.status_code == 503, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert int(r.headers["retry-after"]) > 0 and r.json()["type"].endswith("/queue_full")
    assert _count(MeasurementSession) == 2 and _count(Job) == 2  # nothing half-stored
    assert execute_job(jobs[0], "test-worker") == "succeeded"  # one leaves the queue
    assert client.post("/v1/sessions", json=_session(3)).status_code == 202
