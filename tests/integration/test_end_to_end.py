"""Upload over HTTP, a worker in another process runs the job, the test reads the result.

Runs embedded (SQLite + database-polling runner) by default and against PostgreSQL +
Redis + Celery when ``.ci/run`` sets LVMCAL_TEST_DATABASE_URL / LVMCAL_TEST_BROKER_URL.
"""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from service.api.app import create_app
from service.db.engine import unit_of_work
from service.db.models import AuditEvent, CalibrationVersion, JobResult
from tests.integration.conftest import kill_hard, wait_for
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload

SIGMA = 0.001  # mm


def _network(client: TestClient, nid: str = "cell-e2e") -> str:
    r = client.post("/v1/networks", json={"id": nid, "name": "E2E", "kind": "multilateration"})
    assert r.status_code == 201, r.text
    return nid


def _session(network: str, seed: int, stations=None, perturb: float = 200.0):
    rng = np.random.default_rng(seed)
    st, home, tg = selfcal_truth(rng, m=20) if stations is None else selfcal_truth(
        rng, m=20, stations=stations)
    lengths = relative_lengths(st, home, tg, SIGMA, rng)
    start = st + rng.uniform(-perturb, perturb, st.shape)  # the paper's +-200 mm starts
    return st, home, selfcal_upload(network, lengths, SIGMA, nominal=start)


def _finished(client: TestClient, job_id: str):
    def check():
        job = client.get(f"/v1/jobs/{job_id}").json()
        return job if job["status"] in ("succeeded", "failed") else None
    return check


def test_selfcal_upload_runs_on_a_worker_process(live_env, start_worker):
    start_worker()
    with TestClient(create_app()) as client:
        net = _network(client)
        truth, home, body = _session(net, seed=11)
        r = client.post("/v1/sessions", json=body)
        assert r.status_code == 202, r.text
        job = wait_for(_finished(client, r.json()["job"]["id"]), 90, "the job to finish")
        assert job["status"] == "succeeded", job
        res = client.get(f"/v1/jobs/{job['id']}/result").json()
    result = res["result"]
    assert result["converged"] and result["station_ids"] == ["B1", "B2", "B3", "B4"]
    # recovered within the stated uncertainty (3-2-1 datum: truth is already in that frame)
    names = result["parameter_names"]
    est = dict(zip(names, result["parameters"], strict=True))
    sig = dict(zip(names, result["parameter_sigmas"], strict=True))
    want = {"x2": truth[1, 0], "x3": truth[2, 0], "y3": truth[2, 1], "x4": truth[3, 0],
            "y4": truth[3, 1], "z4": truth[3, 2], "x0": home[0], "y0": home[1], "z0": home[2]}
    for k, v in want.items():
        assert abs(est[k] - v) < 5 * sig[k], (k, est[k], v, sig[k])
    assert 0.002 < max(sig.values()) < 0.1  # Table 1's size, not a degenerate figure
    assert res["calibration_version"]["number"] == 1


def test_degenerate_session_fails_with_reason(live_env, start_worker):
    start_worker()
    flat = np.array([[0, 0, 0], [3000, 0, 0], [1500, 2598, 0], [1500, 866, 0.0]])
    with TestClient(create_app()) as client:
        net = _network(client)
        _, _, body = _session(net, seed=3, stations=flat, perturb=0.0)  # planned flat
        r = client.post("/v1/sessions", json=body)
        job = wait_for(_finished(client, r.json()["job"]["id"]), 90, "the job to finish")
    assert job["status"] == "failed"
    assert job["error"]["reason"] == "coplanar_stations", job["error"]
    assert job["error"]["field"] == "data.stations[].nominal"
    assert "coplanar" in job["error"]["message"]


def test_worker_killed_mid_job_is_finished_by_the_next_exactly_once(live_env, start_worker):
    doomed = start_worker(LVMCAL_FAILPOINT_SLEEP_BEFORE_STORE_S="8")
    with TestClient(create_app()) as client:
        net = _network(client)
        _, _, body = _session(net, seed=5)
        job_id = client.post("/v1/sessions", json=body).json()["job"]["id"]
        wait_for(lambda: client.get(f"/v1/jobs/{job_id}").json()["status"] == "running", 60,
                 "the first worker to claim the job")
        import time

        time.sleep(1.0)  # inside the job: solved, not yet stored
        kill_hard(doomed)  # SIGKILL
        start_worker()
        job = wait_for(_finished(client, job_id), 90, "the second worker to finish the job")
    assert job["status"] == "succeeded", job
    assert job["attempts"] == 2
    with unit_of_work() as db:
        n_results = db.scalar(select(func.count()).select_from(JobResult)
                              .where(JobResult.job_id == job_id))
        n_versions = db.scalar(select(func.count()).select_from(CalibrationVersion))
        actions = list(db.execute(select(AuditEvent.action).where(
            AuditEvent.subject_id == job_id)).scalars())
    assert (n_results, n_versions) == (1, 1)
    assert actions.count("job.started") == 2 and actions.count("job.succeeded") == 1


def test_job_over_its_time_limit_fails_with_reason(live_env, start_worker):
    start_worker(LVMCAL_FAILPOINT_SLEEP_BEFORE_STORE_S="20", LVMCAL_JOB_TIME_LIMIT_S="2")
    with TestClient(create_app()) as client:
        net = _network(client)
        _, _, body = _session(net, seed=8)
        job_id = client.post("/v1/sessions", json=body).json()["job"]["id"]
        job = wait_for(_finished(client, job_id), 60, "the job to time out")
    assert job["status"] == "failed" and job["error"]["reason"] == "time_limit", job
    assert job["attempts"] == 1
