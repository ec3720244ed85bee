"""A database fault during a job is not one of the job's attempts: a job whose store fails
because the database went away is requeued with its attempt refunded, however often, and
finishes once the database is back (only its own crashes count towards max_attempts)."""

from __future__ import annotations

import numpy as np
from sqlalchemy.exc import OperationalError

from service.db.engine import unit_of_work
from service.db.models import Job
from service.usecases import jobs as jobs_uc
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _upload(client, network) -> str:
    rng = np.random.default_rng(5)
    st, home, tg = selfcal_truth(rng)
    r = client.post("/v1/sessions", json=selfcal_upload(
        network, relative_lengths(st, home, tg, 0.001, rng), 0.001, nominal=st))
    assert r.status_code == 202, r.text
    return r.json()["job"]["id"]


def test_database_faults_do_not_use_up_attempts(client, network, monkeypatch):
    job_id = _upload(client, network)
    real = jobs_uc.store_outcome

    def down(*_a, **_k):
        raise OperationalError("INSERT", {}, Exception("server closed the connection"))

    monkeypatch.setattr(jobs_uc, "store_outcome", down)
    for _ in range(5):  # more than max_attempts (3)
        assert jobs_uc.execute_job(job_id, "w") == "requeued"
        with unit_of_work() as db:
            job = db.get(Job, job_id)
            assert job.status == "queued" and job.attempts == 0
    monkeypatch.setattr(jobs_uc, "store_outcome", real)
    assert jobs_uc.execute_job(job_id, "w") == "succeeded"


def test_the_jobs_own_crashes_still_count(client, network, monkeypatch):
    job_id = _upload(client, network)
    monkeypatch.setattr(jobs_uc, "store_outcome",
                        lambda *_a, **_k: (_ for _ in ()).throw(ValueError("bug")))
    outcomes = [jobs_uc.execute_job(job_id, "w") for _ in range(3)]
    assert outcomes == ["requeued", "requeued", "failed"]
