"""The published upload examples are real sessions: each validates as a SessionUpload, is
accepted by POST /v1/sessions (networks created first, measurements after a reviewed and
activated calibration) and its job succeeds; the OpenAPI document shows every one of them."""

from __future__ import annotations

from pydantic import TypeAdapter

from schemas.sessions import SESSION_KINDS, SessionUpload
from service.api.examples import NETWORK_EXAMPLES, UPLOAD_EXAMPLES
from service.usecases.jobs import execute_job

REVIEWER = {"X-Actor": "rita.reviewer", "X-Roles": "reviewer"}


def run_upload(client, body: dict) -> dict:
    """Upload (202), run the job here as a worker would (no HTML / PDF), return its state."""
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 202, r.text
    execute_job(r.json()["job"]["id"], "test-worker")
    return client.get(r.headers["Location"]).json()


def _value(kind: str) -> dict:
    return UPLOAD_EXAMPLES[kind]["value"]


def test_there_is_one_valid_example_per_session_kind():
    assert set(UPLOAD_EXAMPLES) == set(SESSION_KINDS)
    adapter = TypeAdapter(SessionUpload)
    for kind, example in UPLOAD_EXAMPLES.items():
        assert example["summary"] and example["description"]
        assert adapter.validate_python(example["value"]).kind == kind


def test_the_openapi_document_shows_every_example(client):
    spec = client.get("/openapi.json").json()
    upload = spec["paths"]["/v1/sessions"]["post"]["requestBody"]["content"]
    assert upload["application/json"]["examples"] == UPLOAD_EXAMPLES
    create = spec["paths"]["/v1/networks"]["post"]["requestBody"]["content"]
    assert create["application/json"]["examples"] == NETWORK_EXAMPLES


def _activate(client, network: str, number: int) -> None:
    base = f"/v1/networks/{network}/versions/{number}"
    r = client.post(base + "/approve", headers=REVIEWER,
                    json={"meaning": "residuals and uncertainties reviewed"})
    assert r.status_code == 200, r.text
    assert client.post(base + "/activate", headers=REVIEWER, json={}).status_code == 200


def test_multilateration_examples_are_accepted_and_run(client):
    for ex in NETWORK_EXAMPLES.values():
        assert client.post("/v1/networks", json=ex["value"]).status_code == 201
    job = run_upload(client, _value("multilateration.selfcal"))
    assert job["status"] == "succeeded" and job["qa_verdict"] == "pass", job
    assert job["created_version"]["number"] == 1
    # a measurement needs an active version
    r = client.post("/v1/sessions", json=_value("multilateration.measure"))
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "data.calibration_version"
    _activate(client, "cell-7", 1)
    job = run_upload(client, _value("multilateration.measure"))
    assert job["status"] == "succeeded", job
    res = client.get(f"/v1/jobs/{job['id']}/result").json()["result"]
    assert res["calibration_version"]["number"] == 1
    assert res["reference_checks"][0]["en"] < 1
    job = run_upload(client, _value("multilateration.plan"))
    assert job["status"] == "succeeded", job


def test_wmps_examples_are_accepted_and_run(client):
    assert client.post("/v1/networks", json=NETWORK_EXAMPLES["wmps"]["value"]).status_code == 201
    job = run_upload(client, _value("wmps.orientation"))
    assert job["status"] == "succeeded" and job["qa_verdict"] == "pass", job
    _activate(client, "hall-2", 1)
    job = run_upload(client, _value("wmps.measure"))
    assert job["status"] == "succeeded", job
    res = client.get(f"/v1/jobs/{job['id']}/result").json()["result"]
    assert res["calibration_version"]["number"] == 1 and set(res["status"]) == {"ok"}
    job = run_upload(client, _value("wmps.import"))
    assert job["status"] == "succeeded", job
    assert job["created_version"]["number"] == 2
