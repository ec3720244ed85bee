"""Input limits and work budgets (issue 13, docs/limits.md): an upload that one worker could
not finish well inside the job time limit, a body of millions of bad cells, JSON nested
thousands deep or numbers near the float range answer a small 422 naming the field and the
limit - never a 500, never a job - and nothing is stored; uploads at the limits are
accepted. Parsing runs off the event loop: liveness answers while an upload is validated."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from schemas import budgets
from schemas.budgets import LIMITS, MAX_DEPTH, MAX_ERRORS, json_structure
from service.api import parsing
from tests.service.test_csv_uploads import BOUNDARY, CTYPE, _multipart
from tests.service.test_uploads import _counts
from tests.support.sessions import NOMINAL_STATIONS, relative_lengths, selfcal_upload

SELFCAL = LIMITS["multilateration.selfcal"]
PLAN = LIMITS["multilateration.plan"]
MEASURE = LIMITS["multilateration.measure"]
ORIENT = LIMITS["wmps.orientation"]
WMEASURE = LIMITS["wmps.measure"]
RING8 = np.array([[1500 + 2500 * np.cos(a), 1500 + 2500 * np.sin(a), 2000 + h]
                  for a, h in zip(2 * np.pi * np.arange(8) / 8, [-900, 900] * 4, strict=True)])


def _lengths(m: int, stations=NOMINAL_STATIONS, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = np.array([0.0, 0.0, 500.0]), np.array([3000.0, 3000.0, 3500.0])
    pts = lo + (hi - lo) * rng.random((m + 1, 3))
    return relative_lengths(np.asarray(stations, float), pts[0], pts[1:], 0.001, rng)


def _post_json(client, body) -> tuple:
    before = _counts()
    raw = body if isinstance(body, bytes) else json.dumps(body).encode()
    r = client.post("/v1/sessions", content=raw, headers={"Content-Type": "application/json"})
    return r, before


def _refused(r, before, field: str, reason: str) -> dict:
    """The problem of a refused upload (422, naming field and reason, nothing stored)."""
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    errors = r.json()["errors"]
    match = [e for e in errors if (e["field"], e["reason"]) == (field, reason)]
    assert match, errors
    assert _counts() == before
    return match[0]


def _measure_body(network: str, rows: list, stations: int = 4) -> dict:
    return {"network_id": network, "kind": "multilateration.measure",
            "measured_at": "2026-12-01T08:00:00Z", "operator": "test",
            "data": {"station_ids": [f"B{i + 1}" for i in range(stations)], "sigma": 0.001,
                     "lengths": rows}}


# --- error lists -----------------------------------------------------------------------------


def test_a_million_bad_cells_answer_a_small_problem_with_the_count_of_the_rest(client,
                                                                                network):
    # the case: 800,000 cells that are not numbers (100,000 rows x 8, a 4.4 MB body)
    r, before = _post_json(client, _measure_body(network, [["x"] * 8] * 100_000, 8))
    assert r.status_code == 422, r.text[:500]
    assert len(r.content) < 100_000
    errors = r.json()["errors"]
    assert len(errors) == MAX_ERRORS + 1
    assert errors[0] == {"field": "data.lengths[0][0]", "reason": "float_parsing",
                         "message": "Input should be a valid number, unable to parse "
                                    "string as a number"}
    assert errors[MAX_ERRORS - 1]["field"] == "data.lengths[12][3]"  # row by row, in order
    assert errors[-1]["field"] == "body" and errors[-1]["reason"] == "more_errors"
    assert "799,900 more errors" in errors[-1]["message"]
    assert _counts() == before


def test_errors_of_several_tables_and_fields_are_all_listed_when_few(client, network):
    body = selfcal_upload(network, _lengths(12), 0.001, nominal=NOMINAL_STATIONS)
    body["data"]["absolute"] = (np.abs(_lengths(12)) + 100).tolist()
    body["data"]["lengths"][3][1] = "x"
    body["data"]["lengths"][7][2] = [1]
    body["data"]["absolute"][5][0] = "y"
    body["data"]["sigma"] = -1
    del body["operator"]
    r, before = _post_json(client, body)
    assert r.status_code == 422
    got = [(e["field"], e["reason"]) for e in r.json()["errors"]]
    assert sorted(got) == sorted([
        ("operator", "missing"), ("data.lengths[3][1]", "float_parsing"),
        ("data.lengths[7][2]", "float_type"), ("data.absolute[5][0]", "float_parsing"),
        ("data.sigma", "greater_than")]), got
    assert not any(e["reason"] == "more_errors" for e in r.json()["errors"])
    assert _counts() == before


def test_csv_with_180_000_bad_cells_answers_a_small_problem(client, network):
    meta = {"network_id": network, "kind": "multilateration.selfcal",
            "measured_at": "2026-12-01T08:00:00Z", "operator": "test",
            "data": {"stations": [{"id": f"B{i}"} for i in range(1, 5)], "sigma": 0.001}}
    rows = 60_000  # 3 bad cells each: not a number, overflowing, a long string
    text = "target,B1,B2,B3,B4\n" + "".join(f"P{j},x,1e999,,{'z' * 60}\n"
                                            for j in range(rows))
    before = _counts()
    r = client.post("/v1/sessions", headers={"Content-Type": CTYPE}, content=_multipart(
        [("session", "application/json", json.dumps(meta).encode()),
         ("lengths", "text/csv", text.encode())]))
    assert r.status_code == 422, r.text[:500]
    assert len(r.content) < 100_000  # long cells are cut in messages too
    errors = r.json()["errors"]
    assert len(errors) == MAX_ERRORS + 1
    assert errors[0]["field"] == "lengths.csv: row 2, column B1"
    assert errors[1]["reason"] == "non_finite"
    assert errors[2]["message"].startswith("'" + "z" * 40 + "...'")
    assert f"{3 * rows - MAX_ERRORS:,} more errors" in errors[-1]["message"]
    assert _counts() == before


# --- nesting ---------------------------------------------------------------------------------


def test_json_structure_counts_depth_and_keys_outside_strings():
    doc = {"a": {"b": [1, {"c": '"[{\\'}, {"d": 2, "e": 3, "f": "]}}"}]}, "g": "\\\\"}
    assert json_structure(json.dumps(doc).encode()) == (4, 3)
    assert json_structure(b"[" * 3000 + b"]" * 3000) == (3000, 0)
    assert json_structure(b'"[[[["') == (0, 0)
    many = {f"k{i}": {"x": i} for i in range(300)}
    assert json_structure(json.dumps(many).encode()) == (2, 300)


def _deep(levels: int) -> bytes:
    return b'{"network_id": "cell-1", "data": ' + b"[" * levels + b"]" * levels + b"}"


def test_json_body_nested_3000_deep_answers_too_deep(client, network):
    r, before = _post_json(client, _deep(3000))
    e = _refused(r, before, "body", "too_deep")
    assert "nested 3001 levels deep" in e["message"]
    assert str(MAX_DEPTH) in e["message"]
    # a body at the limit is parsed (and refused for what it is, not for its depth)
    r, _ = _post_json(client, _deep(MAX_DEPTH - 1))
    assert r.status_code == 422 and "too_deep" not in r.text


def test_multipart_session_part_nested_3000_deep_answers_too_deep(client, network):
    for part in (_deep(3000), b"[" * 3000 + b"]" * 3000):
        before = _counts()
        r = client.post("/v1/sessions", headers={"Content-Type": CTYPE}, content=_multipart(
            [("session", "application/json", part),
             ("lengths", "text/csv", b"target,B1\nP1,1\n")]))
        _refused(r, before, "session", "too_deep")


def test_an_object_with_thousands_of_keys_answers_too_many_keys(client, network):
    body = selfcal_upload(network, _lengths(12), 0.001)
    body["data"]["options"] = {f"unknown_{i}": i for i in range(100_000)}
    r, before = _post_json(client, body)
    e = _refused(r, before, "body", "too_many_keys")
    assert "100000" in e["message"] or "100,000" in e["message"]
    assert len(r.content) < 10_000


# --- numbers near the float range ------------------------------------------------------------

_PLAN = {"kind": "multilateration.plan", "measured_at": "2026-12-01T08:00:00Z",
         "operator": "planner",
         "data": {"sigma": 0.001, "stations": [{"id": f"B{i + 1}", "nominal": p.tolist()}
                                               for i, p in enumerate(NOMINAL_STATIONS)],
                  "targets": [[500.0 + 100 * k, 400.0, 900.0 + 50 * k] for k in range(10)]}}


def _plan(network: str, **data) -> dict:
    body = json.loads(json.dumps({**_PLAN, "network_id": network}))
    body["data"].update(data)
    return body


@pytest.mark.parametrize(("volume", "field", "reason"), [
    ({"min": [-1e308] * 3, "max": [1e308] * 3, "step": 300.0}, "data.volume.min[0]",
     "greater_than_equal"),
    ({"min": [0, 0, 0], "max": [1e308, 1, 1], "step": 300.0}, "data.volume.max[0]",
     "less_than_equal"),
    ({"min": [0, 0, 0], "max": [3000, 3000, 3000], "step": 1e-300}, "data.volume",
     "work_budget_exceeded"),  # ~1e909 grid points: no int(inf)
    ({"min": [-1e9] * 3, "max": [1e9] * 3, "step": 1.0}, "data.volume", "work_budget_exceeded"),
])
def test_absurd_plan_volumes_answer_422_not_500(client, network, volume, field, reason):
    r, before = _post_json(client, _plan(network, volume=volume))
    e = _refused(r, before, field, reason)
    if reason == "work_budget_exceeded":
        assert f"{PLAN.max_grid_points:,}" in e["message"] and "step" in e["message"]


def test_huge_coordinates_sigmas_and_version_numbers_answer_422(client, network):
    cases = [
        (selfcal_upload(network, _lengths(12), 0.001, nominal=NOMINAL_STATIONS * 1e300),
         "data.stations[1].nominal[0]", "less_than_equal"),
        (selfcal_upload(network, np.abs(_lengths(12)) * 1e300 + 1e300, 0.001),
         "data.lengths[0][0]", "less_than_equal"),
        (selfcal_upload(network, _lengths(12), 1e-300), "data.sigma", "greater_than_equal"),
        (selfcal_upload(network, _lengths(12), 1e300), "data.sigma", "less_than_equal"),
        ({**_measure_body(network, [[1.0] * 4] * 3),
          "data": {**_measure_body(network, [[1.0] * 4] * 3)["data"],
                   "calibration_version": 10**30}},
         "data.calibration_version.", "less_than_equal"),
    ]
    for body, field, reason in cases:
        r, before = _post_json(client, body)
        assert r.status_code == 422, (field, r.text[:300])
        fields = {(e["field"], e["reason"]) for e in r.json()["errors"]}
        assert any(f.startswith(field) and why == reason for f, why in fields), (field, fields)
        assert _counts() == before


# --- table sizes and work budgets ------------------------------------------------------------


def test_selfcal_readings_budget_refuses_one_row_more_than_the_limit(client, network):
    m = SELFCAL.max_readings // 8
    L = _lengths(m + 1, RING8)
    r, before = _post_json(client, selfcal_upload(network, L[:m], 0.001, nominal=RING8))
    assert r.status_code == 202, r.text[:500]  # 8 x m readings: exactly at the budget
    r, before = _post_json(client, selfcal_upload(network, L, 0.001, nominal=RING8))
    e = _refused(r, before, "data.lengths", "work_budget_exceeded")
    assert f"{8 * (m + 1):,} readings" in e["message"]
    assert f"{SELFCAL.max_readings:,}" in e["message"] and "split the session" in e["message"]


def test_selfcal_without_nominal_stations_has_a_smaller_readings_budget(client, network):
    m = SELFCAL.max_readings_without_nominal // 8
    L = _lengths(m + 1, RING8)
    r, _ = _post_json(client, selfcal_upload(network, L[:m], 0.001))
    assert r.status_code == 202, r.text[:500]
    r, before = _post_json(client, selfcal_upload(network, L, 0.001))
    e = _refused(r, before, "data.lengths", "work_budget_exceeded")
    assert "without a nominal position for every station" in e["message"]
    assert f"{SELFCAL.max_readings_without_nominal:,}" in e["message"]
    # the same readings with nominal stations are within the budget
    r, _ = _post_json(client, selfcal_upload(network, L, 0.001, nominal=RING8))
    assert r.status_code == 202, r.text[:500]


def test_selfcal_monte_carlo_budget_names_the_trials(client, network):
    m = SELFCAL.max_readings // 8
    L = _lengths(m, RING8)
    most = SELFCAL.max_trial_readings // (8 * m)
    r, _ = _post_json(client, selfcal_upload(network, L, 0.001, nominal=RING8,
                                             monte_carlo_trials=most))
    assert r.status_code == 202, r.text[:500]
    r, before = _post_json(client, selfcal_upload(network, L, 0.001, nominal=RING8,
                                                  monte_carlo_trials=most + 1))
    e = _refused(r, before, "data.options.monte_carlo_trials", "work_budget_exceeded")
    assert f"at most {most:,} trials" in e["message"]


def test_four_station_targets_are_limited_for_the_joint_tests_of_data_snooping(client,
                                                                                network):
    c = SELFCAL.max_joint_targets
    L = _lengths(c + 1)
    r, _ = _post_json(client, selfcal_upload(network, L[:c], 0.001))
    assert r.status_code == 202, r.text[:500]
    r, before = _post_json(client, selfcal_upload(network, L, 0.001))
    e = _refused(r, before, "data.lengths", "work_budget_exceeded")
    assert f"{c + 1:,} targets may be tested jointly" in e["message"]
    assert f"{c + 1:,} with exactly 4 readings" in e["message"]
    assert "reject_outliers" in e["message"]
    # without data snooping the same session is within budget
    r, _ = _post_json(client, selfcal_upload(network, L, 0.001, reject_outliers=False))
    assert r.status_code == 202, r.text[:500]
    # 5 stations: targets that snooping's removals (10 % of the readings) can bring down
    # to 4 readings count too: 60 targets with 4 readings + 284 of the 520 with 5
    L = _lengths(580, RING8[:5])
    L[520:, 0] = np.nan
    r, before = _post_json(client, selfcal_upload(network, L, 0.001, nominal=RING8[:5]))
    e = _refused(r, before, "data.lengths", "work_budget_exceeded")
    for part in ("344 targets may be tested jointly", "60 with exactly 4 readings",
                 "284 that its removals"):
        assert part in e["message"], e["message"]


def test_table_sizes_are_refused_before_their_cells_are_validated(client, network):
    cases = [
        (selfcal_upload(network, np.zeros((1, 4)), 0.001), "lengths",
         [[]] * (SELFCAL.max_targets + 1), "data.lengths", "too_many_targets"),
        (_measure_body(network, []), "lengths", [[]] * (MEASURE.max_points + 1),
         "data.lengths", "too_many_points"),
        (_plan(network), "targets", [[]] * (PLAN.max_targets + 1), "data.targets",
         "too_many_targets"),
    ]
    for body, name, rows, field, reason in cases:
        body["data"][name] = rows
        r, before = _post_json(client, body)
        e = _refused(r, before, field, reason)
        assert f"{len(rows):,}" in e["message"] and f"{len(rows) - 1:,}" in e["message"]
        assert len(r.json()["errors"]) == 1  # the cells were not looked at


def _wmps_body(network: str, kind: str, receivers: list) -> dict:
    data = {"receivers": receivers}
    if kind == "wmps.orientation":
        data.update(sigma_angle=1e-5, transmitters=[
            {"id": f"T{t}", "planes": [[0, 1, 0.5, -1.5], [0.5, 0, -0.5, 1]]}
            for t in range(4)])
    else:
        data.update(transmitter_ids=[f"T{t}" for t in range(4)], weighting="unweighted",
                    sigma_angle=1e-5)
    return {"network_id": network, "kind": kind, "measured_at": "2026-12-01T08:00:00Z",
            "operator": "test", "data": data}


def test_wmps_receivers_and_plane_readings_are_limited(client):
    r = client.post("/v1/networks", json={"id": "w", "name": "W", "kind": "wmps"})
    assert r.status_code == 201
    for kind, most in (("wmps.orientation", ORIENT.max_receivers),
                       ("wmps.measure", WMEASURE.max_receivers)):
        r, before = _post_json(client, _wmps_body("w", kind, [{}] * (most + 1)))
        e = _refused(r, before, "data.receivers", "too_many_receivers")
        assert f"{most + 1:,} receivers" in e["message"]
    # plane observations: receivers x 4 transmitters x 2 (repeated scans averaged into one)
    pair = [[1.0, 2.0]] * 4
    n = ORIENT.max_readings // 8
    receivers = [{"id": f"R{k}", "angles": pair} for k in range(n - 1)]
    receivers.append({"id": "S", "scans": [pair] * 1000})
    r, _ = _post_json(client, _wmps_body("w", "wmps.orientation", receivers))
    assert r.status_code == 202, r.text[:500]  # at the budget, 1,000 scans of one receiver
    receivers.append({"id": "one-more", "angles": pair})
    r, before = _post_json(client, _wmps_body("w", "wmps.orientation", receivers))
    e = _refused(r, before, "data.receivers", "work_budget_exceeded")
    assert f"{8 * (n + 1):,} plane observations" in e["message"]


def test_every_limit_is_documented_with_its_value():
    text = (parsing.__file__.rsplit("/service/", 1)[0] + "/docs/limits.md")
    doc = open(text, encoding="utf-8").read()
    for kind, lim in LIMITS.items():
        assert f"`{kind}`" in doc
        for value in vars(lim).values():
            assert f"{value:,}" in doc, (kind, value)
    for value in (budgets.MAX_DEPTH, budgets.MAX_KEYS, budgets.MAX_ERRORS, budgets.MAX_CELLS):
        assert f"{value:,}" in doc


# --- parsing off the event loop ----------------------------------------------------------


def test_liveness_answers_while_an_upload_is_being_validated(client, network, monkeypatch):
    """The upload handler validates in the thread pool (large bodies: in the parser
    process), never on the event loop: while one upload is held inside validation, a
    liveness probe is answered. Events, not timings: if validation ran on the loop, the
    probe could not be answered before the upload is released (the joins below are
    deadlock guards, generous on a loaded machine)."""
    entered, release = threading.Event(), threading.Event()
    real = parsing.validate_any

    def held(raw: bytes, content_type: str):
        entered.set()
        assert release.wait(120), "never released"
        return real(raw, content_type)

    monkeypatch.setattr(parsing, "validate_any", held)
    meta = {"network_id": network, "kind": "multilateration.measure",
            "measured_at": "2026-12-01T08:00:00Z", "operator": "test",
            "data": {"station_ids": ["B1", "B2", "B3", "B4"], "sigma": 0.001}}
    text = "target,B1,B2,B3,B4\n" + "".join(f"P{j},1,2,3,4\n" for j in range(100_000))
    body = _multipart([("session", "application/json", json.dumps(meta).encode()),
                       ("lengths", "text/csv", text.encode())])
    assert len(body) > parsing.INLINE_LIMIT  # validated in the parser process
    result: dict = {}
    upload = threading.Thread(target=lambda: result.update(up=client.post(
        "/v1/sessions", content=body, headers={"Content-Type": CTYPE})))
    upload.start()
    assert entered.wait(120), "the upload never reached validation"
    probe = threading.Thread(target=lambda: result.update(live=client.get("/v1/health/live")))
    probe.start()
    probe.join(120)
    answered = not probe.is_alive() and result["live"].status_code == 200
    release.set()
    upload.join(120)
    assert answered, "liveness was not answered while an upload was being validated"
    # the upload itself was then validated as usual (no calibration version: 422, named)
    assert result["up"].status_code == 422, result["up"].text[:300]
    assert result["up"].json()["errors"][0]["reason"] == "unknown_calibration_version"
    assert BOUNDARY in CTYPE
