"""Property tests (hypothesis, derandomised, small): cursors, actor names, problem bodies,
uploads of random finite numbers in valid shapes.

* a cursor made by ``encode_cursor`` decodes to its key; any other string either decodes to
  a key of the right types (that re-encodes to a cursor decoding the same) or is refused
  with 422 ``bad_cursor`` (never another exception: no 500);
* ``normalise_actor`` is idempotent and does not depend on case;
* every 4xx the API answers to random path segments, query values and JSON bodies is an
  ``application/problem+json`` body matching ``schemas/problems.Problem``;
* self-calibration uploads whose lengths are any finite numbers (in the valid shape) answer
  202 or a 4xx problem, and an accepted one's job ends ``succeeded`` or ``failed`` (never
  crashes the worker).
"""

from __future__ import annotations

import copy
import string
from datetime import UTC, datetime

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.problems import Problem
from service.api.examples import NETWORK_EXAMPLES, UPLOAD_EXAMPLES
from service.security import normalise_actor
from service.usecases.errors import Unprocessable
from service.usecases.pagination import decode_cursor, encode_cursor

FAST = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])
API = settings(FAST, max_examples=15)

INT64 = st.integers(min_value=0, max_value=2**63 - 1)
TEXT = st.text(st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)),
               max_size=40)
TIMES = st.datetimes(min_value=datetime(1970, 1, 1), max_value=datetime(9000, 1, 1),
                     timezones=st.just(UTC))


@FAST
@given(st.one_of(INT64.map(lambda v: ((v,), (int,))),
                 TEXT.map(lambda v: ((v,), (str,))),
                 st.tuples(TIMES, TEXT).map(lambda v: (v, (datetime, str)))))
def test_cursor_round_trips(key_types):
    key, types = key_types
    got = decode_cursor(encode_cursor(*key), *types)
    assert got == (key[0] if len(key) == 1 else key)


@FAST
@given(st.text(max_size=80), st.sampled_from([(int,), (str,), (datetime, str)]))
def test_any_other_string_is_a_key_or_bad_cursor(text, types):
    try:
        got = decode_cursor(text, *types)
    except Unprocessable as e:
        assert e.field == "cursor" and e.reason == "bad_cursor"
        return
    key = got if len(types) > 1 else (got,)
    assert decode_cursor(encode_cursor(*key), *types) == got


@FAST
@given(st.text(max_size=60))
def test_normalise_actor_is_idempotent(name):
    once = normalise_actor(name)
    assert normalise_actor(once) == once


@FAST
@given(st.text(string.ascii_letters + string.digits + " ._-äöüßéÉÄÖÜ", max_size=60))
def test_normalise_actor_ignores_case(name):
    assert normalise_actor(name.upper()) == normalise_actor(name.lower()) \
        == normalise_actor(name)


@pytest.fixture
def api(client):
    for ex in NETWORK_EXAMPLES.values():
        assert client.post("/v1/networks", json=ex["value"]).status_code == 201
    return client


def _assert_problem_or_ok(r) -> None:
    assert r.status_code < 500, (r.status_code, r.text[:300])
    if r.status_code >= 400:
        assert r.headers["content-type"].startswith("application/problem+json")
        body = Problem.model_validate(r.json())
        assert body.status == r.status_code


SEGMENT = st.text(st.characters(min_codepoint=32, max_codepoint=0x2FFF,
                                blacklist_characters="/?#%"), min_size=1, max_size=30)
JSONISH = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | TEXT,
                       lambda inner: st.lists(inner, max_size=4)
                       | st.dictionaries(TEXT, inner, max_size=4), max_leaves=12)


@API
@given(segment=SEGMENT, value=st.text(max_size=30),
       path=st.sampled_from(["/v1/networks/{s}", "/v1/jobs/{s}", "/v1/sessions/{s}",
                             "/v1/networks/cell-7/versions/{s}", "/v1/jobs/{s}/result",
                             "/v1/networks/{s}/versions/diff"]),
       param=st.sampled_from(["cursor", "limit", "from", "to", "status", "kind"]))
def test_any_4xx_of_a_read_is_a_problem(api, segment, value, path, param):
    r = api.get(path.format(s=segment), params={param: value},
                headers={"X-Roles": "auditor"})
    _assert_problem_or_ok(r)


@API
@given(body=JSONISH, path=st.sampled_from(["/v1/networks", "/v1/sessions",
                                           "/v1/networks/cell-7/versions/1/approve",
                                           "/v1/networks/cell-7/tolerances", "/v1/keys"]))
def test_any_4xx_of_a_write_is_a_problem(api, body, path):
    method = "PUT" if path.endswith("tolerances") else "POST"
    r = api.request(method, path, json=body, headers={"X-Roles": "admin"})
    _assert_problem_or_ok(r)


FINITE = st.floats(allow_nan=False, allow_infinity=False)
READING = st.one_of(FINITE, st.floats(-5000, 5000), st.none())


@API
@given(lengths=st.lists(st.lists(READING, min_size=4, max_size=4), min_size=1, max_size=24),
       sigma=st.one_of(st.floats(min_value=1e-300, max_value=1e300), st.just(0.001)))
def test_uploads_of_random_finite_numbers_never_5xx(api, lengths, sigma):
    from service.usecases.jobs import execute_job

    body = copy.deepcopy(UPLOAD_EXAMPLES["multilateration.selfcal"]["value"])
    body["data"]["lengths"] = lengths
    body["data"]["sigma"] = sigma
    r = api.post("/v1/sessions", json=body, params={"rerun": "true"})
    _assert_problem_or_ok(r)
    if r.status_code == 202:
        assert execute_job(r.json()["job"]["id"], "prop") in ("succeeded", "failed")
