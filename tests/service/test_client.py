"""service.client.LvmcalClient: every operation it calls is in the published OpenAPI document
(method, path and operationId), and it works against the app in-process: networks, JSON and
multipart uploads, waiting for a job, result and reports, the version life cycle, keys;
errors are ApiError (with the problem) or ServiceUnreachable, one line each."""

from __future__ import annotations

import copy
import inspect
import json
import socket

import pytest
from fastapi.testclient import TestClient

from schemas.publish import OUT
from service.api.app import create_app
from service.api.examples import NETWORK_EXAMPLES, UPLOAD_EXAMPLES
from service.client import OPERATIONS, ApiError, LvmcalClient, ServiceUnreachable
from service.usecases.jobs import execute_job

REVIEWER = {"X-Actor": "rita", "X-Roles": "reviewer"}
ADMIN = {"X-Actor": "ops", "X-Roles": "admin"}


def _published_operations(spec: dict) -> dict[str, tuple[str, str]]:
    return {op["operationId"]: (method.upper(), path)
            for path, ops in spec["paths"].items() for method, op in ops.items()}


@pytest.mark.parametrize("source", ["published", "app"])
def test_every_client_operation_is_in_the_openapi_document(source):
    spec = json.loads((OUT / "openapi.json").read_text()) if source == "published" \
        else create_app().openapi()
    published = _published_operations(spec)
    drift = {op: (where, published.get(op)) for op, where in OPERATIONS.items()
             if published.get(op) != where}
    assert not drift, f"client operations not in the {source} OpenAPI document: {drift}"


def test_every_client_operation_is_used_by_a_method():
    source = inspect.getsource(LvmcalClient)
    unused = [op for op in OPERATIONS if f'"{op}"' not in source]
    assert not unused


@pytest.fixture
def http(env, monkeypatch):
    from service.settings import get_settings

    monkeypatch.setenv("LVMCAL_REPORTS_PDF", "0")
    get_settings.cache_clear()
    with TestClient(create_app()) as c:
        yield c


def _run_queued(_seconds: float) -> None:
    """The pause between polls: run what is queued, as a worker would."""
    from sqlalchemy import select

    from service.db.engine import unit_of_work
    from service.db.models import Job

    with unit_of_work() as db:
        queued = list(db.scalars(select(Job.id).where(Job.status == "queued")))
    for job_id in queued:
        execute_job(job_id, "client-test")


def test_calibrate_review_activate_and_measure(http):
    api = LvmcalClient(http=http)
    reviewer = LvmcalClient(http=http, headers=REVIEWER)
    from service.client import ApiError
    from workers.heartbeat import RunnerHeartbeat

    with pytest.raises(ApiError) as not_ready:  # no job runner has beaten yet
        api.readiness()
    assert not_ready.value.status == 503
    RunnerHeartbeat("embedded", "jobs").beat(first=True)
    assert api.liveness() == {"status": "ok"} and api.readiness()["status"] == "ready"
    net = api.create_network(NETWORK_EXAMPLES["multilateration"]["value"])
    assert net["id"] == "cell-7" and api.get_network("cell-7")["kind"] == "multilateration"
    assert [n["id"] for n in api.list_networks()["items"]] == ["cell-7"]

    accepted = api.upload_session(UPLOAD_EXAMPLES["multilateration.selfcal"]["value"],
                                  idempotency_key="selfcal-1")
    job = api.wait_for_job(accepted["job"]["id"], timeout=30, pause=_run_queued)
    assert job["status"] == "succeeded" and job["created_version"]["number"] == 1
    again = api.upload_session(UPLOAD_EXAMPLES["multilateration.selfcal"]["value"],
                               idempotency_key="selfcal-1")  # 200: the same job
    assert again["job"]["id"] == job["id"]
    assert api.get_job_result(job["id"])["qa_verdict"] == "pass"
    assert api.get_job_report(job["id"])["verdict"]["status"] == "pass"
    raw = api.get_session_raw(accepted["session_id"])
    assert json.loads(raw) == UPLOAD_EXAMPLES["multilateration.selfcal"]["value"]
    assert api.list_jobs(network_id="cell-7", status="succeeded")["items"][0]["id"] == job["id"]

    version = api.get_version("cell-7", 1)
    assert version["status"] == "candidate"
    approved = reviewer.approve_version("cell-7", 1, "residuals and uncertainties reviewed")
    assert approved["version"]["status"] == "approved"
    assert reviewer.activate_version("cell-7", 1)["version"]["status"] == "active"
    assert api.get_active_version("cell-7")["number"] == 1
    assert [v["number"] for v in api.list_versions("cell-7", status="active")["items"]] == [1]
    cov = api.get_version_covariance("cell-7", 1)
    assert cov["shape"] == [len(cov["matrix"]), len(cov["matrix"])]

    # the measurement as multipart: the lengths as a CSV table
    measure = copy.deepcopy(UPLOAD_EXAMPLES["multilateration.measure"]["value"])
    rows = measure["data"].pop("lengths")
    csv = "target,B1,B2,B3,B4\n" + "".join(
        f"P{i + 1},{','.join(map(str, row))}\n" for i, row in enumerate(rows))
    accepted = api.upload_session(measure, tables={"lengths": csv})
    assert api.get_session(accepted["session_id"])["content_type"].startswith(
        "multipart/form-data; boundary=")
    job = api.wait_for_job(accepted["job"]["id"], timeout=30, pause=_run_queued)
    assert job["status"] == "succeeded", job
    assert api.get_job_result(job["id"])["result"]["calibration_version"]["number"] == 1

    events = reviewer.list_audit_events(network_id="cell-7", action="version.activated")
    assert len(events["items"]) == 1
    assert reviewer.verify_audit_chain()["valid"] is True


def test_errors_are_problems_in_one_line(http):
    api = LvmcalClient(http=http)
    with pytest.raises(ApiError) as err:
        api.get_job("no-such-job")
    assert err.value.status == 404 and err.value.problem["status"] == 404
    assert str(err.value).startswith("HTTP 404 ") and "\n" not in str(err.value)
    bad = copy.deepcopy(UPLOAD_EXAMPLES["multilateration.selfcal"]["value"])
    bad["data"]["sigma"] = -1
    with pytest.raises(ApiError) as err:
        api.upload_session(bad)
    assert err.value.status == 422 and err.value.reason == "validation"
    assert "data.sigma: greater_than" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ApiError) as err:
        api.list_audit_events()  # open mode's default role, submitter, may not audit
    assert err.value.status == 403 and err.value.problem["title"]


def test_keys_through_the_api(http):
    admin = LvmcalClient(http=http, headers=ADMIN)
    created = admin.create_api_key("mes-cell-7", ["submitter"],
                                   expires_at="2099-01-01T00:00:00Z")
    assert created["key"].startswith("lvmcal_") and created["roles"] == ["submitter"]
    anonymous = LvmcalClient(http=http)
    with pytest.raises(ApiError) as err:  # keys exist now: the service is closed
        anonymous.list_networks()
    assert err.value.status == 401 and err.value.reason == "unauthorized"
    mes = LvmcalClient(http=http, key=created["key"])
    assert mes.list_networks()["items"] == []
    with pytest.raises(ApiError) as err:
        mes.list_api_keys()
    assert err.value.status == 403
    with pytest.raises(ApiError) as err:
        admin.list_api_keys()  # the open-mode headers are no key any more
    assert err.value.status == 401


def test_an_unreachable_service_is_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with LvmcalClient(f"http://127.0.0.1:{port}", timeout=2) as api:
        with pytest.raises(ServiceUnreachable) as err:
            api.liveness()
    assert f"127.0.0.1:{port}" in str(err.value) and "\n" not in str(err.value)
