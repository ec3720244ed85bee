"""Job failures by cause. A database fault during a job is not one of its attempts: a job
whose store fails because the database went away is requeued with its attempt refunded,
however often, and finishes once the database is back (only its own crashes count towards
max_attempts). Numerically singular data fails at once, with a reason. A request body with
thousands of errors lists 100 and counts the rest."""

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


def test_numerically_singular_data_fails_at_once_with_a_reason(client, network, monkeypatch):
    """An engine LinAlgError is the data's fault: the job fails once, not retried."""
    job_id = _upload(client, network)

    def singular(*_a, **_k):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(jobs_uc, "compute_job", singular)
    assert jobs_uc.execute_job(job_id, "w") == "failed"
    job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["attempts"] == 1 and job["error"]["reason"] == "numerically_singular"


def test_a_request_body_with_many_errors_lists_100_and_counts_the_rest(client):
    body = {"id": "n", "name": "n", "kind": "wmps", **{f"extra{i}": i for i in range(5000)}}
    r = client.post("/v1/networks", json=body, headers={"X-Roles": "admin"})
    assert r.status_code == 422
    errs = r.json()["errors"]
    assert len(errs) == 101 and errs[-1]["reason"] == "more_errors"
    assert "4,900" in errs[-1]["message"] or "4900" in errs[-1]["message"]
