"""Issue 13's hostile inputs, one row each: every one answers a documented 4xx problem.

Each row sends what the contract run of issue 13 found answering 500 (integers beyond 64
bits in cursors, version numbers and ``from`` / ``to``; an empty ``Idempotency-Key`` twice;
a multipart ``session`` part nested 3,000 deep; a plan volume of +-1e308 or a step of
5e-324; a NUL in ``operator`` or a network name; a chunked body over the limit) and checks:

* the status is 4xx (never 5xx) and is documented for that operation in the service's own
  OpenAPI document;
* the body is ``application/problem+json`` with the problem's ``status``;
* nothing was stored: networks, sessions, jobs and audit events are as before.

The concurrent creation of one network (8 threads at once) needs a real server (the
in-process client is not thread-safe): ``lvmcal serve`` on a free port; exactly one 201,
seven 409, no 5xx, one network row.
"""

from __future__ import annotations

import copy
import json
import re
import threading

import httpx
import pytest
from sqlalchemy import func, select

from service.api.examples import NETWORK_EXAMPLES, UPLOAD_EXAMPLES
from service.db.engine import unit_of_work
from service.db.models import AuditEvent, Job, MeasurementSession, Network
from service.usecases.pagination import encode_cursor
from tests.integration import conftest as live
from tests.integration.conftest import free_port, start_serve
from tests.service.test_csv_uploads import BOUNDARY, _multipart

live_env = live.live_env  # the fixture, for the concurrent-creation row

BIG = 2**64  # beyond any 64-bit integer column
REVIEWER = {"X-Actor": "rita", "X-Roles": "reviewer"}
AUDITOR = {"X-Actor": "audrey", "X-Roles": "auditor"}
ADMIN = {"X-Actor": "ada", "X-Roles": "admin"}
PROBLEM = "application/problem+json"


def _counts() -> tuple[int, ...]:
    with unit_of_work() as db:
        return tuple(db.scalar(select(func.count()).select_from(t))
                     for t in (Network, MeasurementSession, Job, AuditEvent))


def _documented(spec: dict, method: str, url: str) -> set[int]:
    """The documented statuses of the operation ``url`` belongs to."""
    path = url.split("?", 1)[0]
    for template, ops in spec["paths"].items():
        rx = "^" + re.sub(r"\{[^/}]+\}", "[^/]+", template.replace(".", r"\.")) + "$"
        if re.match(rx, path) and method.lower() in ops:
            # a literal segment wins over a parameter (versions/diff vs versions/{number})
            if "{" in template and any(
                    t != template and re.match("^" + re.sub(r"\{[^/}]+\}", "[^/]+",
                                                            t.replace(".", r"\.")) + "$",
                                               path) and t.count("{") < template.count("{")
                    and method.lower() in spec["paths"][t] for t in spec["paths"]):
                continue
            return {int(s) for s in ops[method.lower()]["responses"] if s.isdigit()}
    raise AssertionError(f"no operation for {method} {path}")


def _assert_problem(spec: dict, method: str, url: str, r: httpx.Response) -> dict:
    assert 400 <= r.status_code < 500, (r.status_code, r.text[:500])
    assert r.status_code in _documented(spec, method, url), (
        f"{method} {url}: {r.status_code} is not documented")
    assert r.headers["content-type"].startswith(PROBLEM), r.headers["content-type"]
    body = r.json()
    assert body["status"] == r.status_code
    return body


def _plan(**volume) -> dict:
    body = copy.deepcopy(UPLOAD_EXAMPLES["multilateration.plan"]["value"])
    body["data"]["volume"].update(volume)
    return body


def _with_operator(value: str) -> dict:
    body = copy.deepcopy(UPLOAD_EXAMPLES["multilateration.selfcal"]["value"])
    body["operator"] = value
    return body


NESTED = ("[" * 3000 + "]" * 3000).encode()
NESTED_OBJ = ('{"a":' * 3000 + "1" + "}" * 3000).encode()

#: (id, method, url, keyword arguments of the request) -- one row per case of issue 13
CASES = [
    ("cursor-jobs-beyond-64-bits", "GET",
     "/v1/jobs?cursor=" + encode_cursor("2026-12-01T00:00:00+00:00", BIG),
     {}),
    ("cursor-audit-beyond-64-bits", "GET", "/v1/audit/events?cursor=" + encode_cursor(BIG),
     {"headers": AUDITOR}),
    ("cursor-audit-negative-beyond-64-bits", "GET",
     "/v1/audit/events?cursor=" + encode_cursor(-BIG), {"headers": AUDITOR}),
    ("cursor-versions-beyond-64-bits", "GET",
     "/v1/networks/cell-7/versions?cursor=" + encode_cursor(BIG), {}),
    ("cursor-networks-nul", "GET", "/v1/networks?cursor=" + encode_cursor("a\x00b"), {}),
    ("version-number-beyond-64-bits", "GET", f"/v1/networks/cell-7/versions/{BIG}", {}),
    ("version-number-negative-beyond-64-bits", "GET",
     f"/v1/networks/cell-7/versions/{-BIG}", {}),
    ("version-number-beyond-64-bits-covariance", "GET",
     f"/v1/networks/cell-7/versions/{BIG}/covariance", {}),
    ("version-number-beyond-64-bits-record", "GET",
     f"/v1/networks/cell-7/versions/{BIG}/record.json", {}),
    ("version-number-beyond-64-bits-report", "GET",
     f"/v1/networks/cell-7/versions/{BIG}/report.html", {}),
    ("version-number-beyond-64-bits-stations", "GET",
     f"/v1/networks/cell-7/versions/{BIG}/stations.csv", {}),
    ("version-number-beyond-64-bits-approve", "POST",
     f"/v1/networks/cell-7/versions/{BIG}/approve",
     {"headers": REVIEWER, "json": {"meaning": "reviewed"}}),
    ("version-number-beyond-64-bits-activate", "POST",
     f"/v1/networks/cell-7/versions/{BIG}/activate", {"headers": REVIEWER, "json": {}}),
    ("diff-from-beyond-64-bits", "GET", f"/v1/networks/cell-7/versions/diff?from={BIG}&to=1",
     {}),
    ("diff-to-beyond-64-bits", "GET", f"/v1/networks/cell-7/versions/diff?from=1&to={BIG}",
     {}),
    ("diff-from-negative-beyond-64-bits", "GET",
     f"/v1/networks/cell-7/versions/diff?from={-BIG}&to=1", {}),
    ("multipart-session-nested-3000-deep-array", "POST", "/v1/sessions",
     {"content": _multipart([("session", "application/json", NESTED),
                             ("lengths", None, b"target,B1\nP1,1.0\n")]),
      "headers": {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}}),
    ("multipart-session-nested-3000-deep-object", "POST", "/v1/sessions",
     {"content": _multipart([("session", None, NESTED_OBJ),
                             ("lengths", None, b"target,B1\nP1,1.0\n")]),
      "headers": {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}}),
    ("json-session-nested-3000-deep", "POST", "/v1/sessions",
     {"content": NESTED, "headers": {"Content-Type": "application/json"}}),
    ("plan-volume-plus-1e308", "POST", "/v1/sessions",
     {"json": _plan(min=[0.0, 0.0, 0.0], max=[1e308, 1e308, 1e308])}),
    ("plan-volume-minus-plus-1e308", "POST", "/v1/sessions",
     {"json": _plan(min=[-1e308, -1e308, -1e308], max=[1e308, 1e308, 1e308])}),
    ("plan-volume-step-5e-324", "POST", "/v1/sessions", {"json": _plan(step=5e-324)}),
    ("nul-in-operator", "POST", "/v1/sessions", {"json": _with_operator("J.\x00Smith")}),
    ("control-character-in-operator", "POST", "/v1/sessions",
     {"json": _with_operator("J.\x1bSmith")}),
    ("nul-in-network-name", "POST", "/v1/networks",
     {"json": {"id": "cell-9", "name": "Cell\x00 9", "kind": "multilateration"}}),
    ("control-character-in-network-name", "POST", "/v1/networks",
     {"json": {"id": "cell-9", "name": "Cell\x07 9", "kind": "multilateration"}}),
    ("nul-in-network-description", "POST", "/v1/networks",
     {"json": {"id": "cell-9", "name": "Cell 9", "kind": "multilateration",
               "description": "a\x00b"}}),
]

#: cases still failing because of code outside this test's owner: (case id, reason)
KNOWN = {}


@pytest.fixture(scope="module")
def spec() -> dict:
    from service.api.app import create_app

    return create_app().openapi()


@pytest.fixture
def seeded(client):
    """The example networks (cell-7, hall-2)."""
    for ex in NETWORK_EXAMPLES.values():
        assert client.post("/v1/networks", json=ex["value"]).status_code == 201
    return client


@pytest.mark.parametrize(("method", "url", "kw"),
                         [pytest.param(m, u, kw, id=i,
                                       marks=[pytest.mark.xfail(strict=True, reason=KNOWN[i])]
                                       if i in KNOWN else [])
                          for i, m, u, kw in CASES])
def test_hostile_input_answers_a_documented_problem_and_stores_nothing(seeded, spec, method,
                                                                       url, kw):
    before = _counts()
    r = seeded.request(method, url, **kw)
    _assert_problem(spec, method, url, r)
    assert _counts() == before


def test_empty_idempotency_key_twice_is_refused_both_times(seeded, spec):
    before = _counts()
    for _ in range(2):
        r = seeded.post("/v1/sessions", json=UPLOAD_EXAMPLES["multilateration.selfcal"]["value"],
                        headers={"Idempotency-Key": ""})
        body = _assert_problem(spec, "POST", "/v1/sessions", r)
        assert any(e.get("field") in ("Idempotency-Key", "idempotency-key", "header")
                   or "dempotency" in json.dumps(e) for e in body.get("errors", [body])), body
    assert _counts() == before


def test_chunked_body_over_the_limit_answers_413_too_large(env, spec, monkeypatch):
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.settings import get_settings

    monkeypatch.setenv("LVMCAL_MAX_BODY_BYTES", "65536")
    get_settings.cache_clear()
    chunk = b" " * 16384

    def body():  # no Content-Length: Transfer-Encoding chunked, 80 KiB in all
        yield b'{"network_id": "cell-7",'
        for _ in range(5):
            yield chunk

    with TestClient(create_app()) as c:
        before = _counts()
        r = c.post("/v1/sessions", content=body(), headers={"Content-Type": "application/json"})
        assert "content-length" not in {k.lower() for k in r.request.headers}
        problem = _assert_problem(spec, "POST", "/v1/sessions", r)
        assert r.status_code == 413, problem
        assert problem["type"].endswith("too_large") and problem["errors"][0]["reason"] == \
            "too_large"
        assert _counts() == before
    get_settings.cache_clear()


def test_on_a_real_server_eight_concurrent_creations_make_one_and_chunked_is_413(
        live_env, spec, tmp_path):
    """8 threads create one network at once: one 201, seven 409; then a chunked body over
    the limit (h11 over a socket, not the in-process client) answers 413 too."""
    port = free_port()
    proc = start_serve({**live_env, "LVMCAL_MAX_BODY_BYTES": "65536"}, tmp_path, port)
    try:
        base = f"http://127.0.0.1:{port}"
        barrier = threading.Barrier(8)
        answers: list[httpx.Response] = []
        lock = threading.Lock()

        def create() -> None:
            with httpx.Client(base_url=base, timeout=30) as c:
                barrier.wait()
                r = c.post("/v1/networks", json={"id": "race-1", "name": "Race",
                                                 "kind": "multilateration"})
            with lock:
                answers.append(r)

        threads = [threading.Thread(target=create) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        codes = sorted(r.status_code for r in answers)
        assert codes == [201] + [409] * 7, [(r.status_code, r.text[:200]) for r in answers]
        for r in answers:
            if r.status_code != 201:
                _assert_problem(spec, "POST", "/v1/networks", r)
        listed = httpx.get(base + "/v1/networks").json()["items"]
        assert [n["id"] for n in listed].count("race-1") == 1

        def chunks():
            yield b'{"network_id": "race-1",'
            for _ in range(8):
                yield b" " * 16384

        before = _counts()
        r = httpx.post(base + "/v1/sessions", content=chunks(), timeout=30,
                       headers={"Content-Type": "application/json"})
        assert r.request.headers.get("transfer-encoding") == "chunked"
        problem = _assert_problem(spec, "POST", "/v1/sessions", r)
        assert r.status_code == 413 and problem["type"].endswith("too_large"), problem
        assert _counts() == before
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except Exception:
            proc.kill()
