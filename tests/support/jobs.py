"""Running an uploaded job in-process, as a worker would, for the service tests."""

from __future__ import annotations

from service.usecases.jobs import execute_job
from service.usecases.reports import render_report


def run_upload(client, body: dict) -> dict:
    """Upload ``body`` (202), run its job here, render its documents as the runner renders
    them next, and return the job's state."""
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 202, r.text
    job_id = r.json()["job"]["id"]
    if execute_job(job_id, "test-worker") == "succeeded":
        render_report(job_id)
    return client.get(f"/v1/jobs/{job_id}").json()
