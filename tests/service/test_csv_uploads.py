"""Observation tables uploaded as CSV (multipart/form-data): the same session as JSON, the same
result, precise 422 problems naming the CSV row and column, nothing stored on error, and the
body kept verbatim so the worker recomposes the session from it."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from sqlalchemy import func, select

from schemas.csv_tables import TableError, compose_session
from service.db.engine import unit_of_work
from service.db.models import AuditEvent, Job, MeasurementSession
from service.usecases.jobs import execute_job
from service.usecases.sessions import parse_upload
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload

BOUNDARY = "lvmcal-test-boundary-7f3a"
CTYPE = f"multipart/form-data; boundary={BOUNDARY}"


def _counts() -> tuple[int, int, int]:
    with unit_of_work() as db:
        return tuple(db.scalar(select(func.count()).select_from(t))
                     for t in (MeasurementSession, Job, AuditEvent))


def _multipart(parts: list[tuple[str, str | None, bytes]], boundary: str = BOUNDARY) -> bytes:
    """A multipart/form-data body from (name, content type or None, bytes) parts."""
    out = b""
    for name, ctype, body in parts:
        out += (f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; "
                f"filename=\"{name}.dat\"\r\n").encode()
        if ctype:
            out += f"Content-Type: {ctype}\r\n".encode()
        out += b"\r\n" + body + b"\r\n"
    return out + f"--{boundary}--\r\n".encode()


def _lengths_csv(rows: list[list[float | None]], ids: list[str], order: list[str], *,
                 bom: bool = False, newline: str = "\n") -> bytes:
    """A lengths table with the station columns in ``order`` (cells written with repr)."""
    col = [ids.index(s) for s in order]
    lines = ["# relative lengths, mm", "target," + ",".join(order)]
    for j, row in enumerate(rows):
        cells = ["" if row[c] is None else repr(row[c]) for c in col]
        lines.append(f"P{j + 1}," + ",".join(cells))
        if j == 2:
            lines.append("   # a comment in the middle")
            lines.append("")
    text = newline.join(lines) + newline
    return (("\ufeff" if bom else "") + text).encode()


def _selfcal(network: str, m: int = 12, seed: int = 1) -> dict:
    """A solvable selfcal session (JSON dict) with one missing reading."""
    rng = np.random.default_rng(seed)
    st, home, tg = selfcal_truth(rng, m=m)
    body = selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001,
                          nominal=st + rng.uniform(-50, 50, st.shape))
    body["data"]["lengths"][4][2] = None
    return body


def _split(body: dict, *tables: str) -> dict:
    """The JSON envelope without the tables sent as CSV."""
    meta = json.loads(json.dumps(body))
    for t in tables:
        del meta["data"][t]
    return meta


def _selfcal_multipart(body: dict, order=("B3", "B1", "B4", "B2"), **csv_kw) -> bytes:
    ids = [s["id"] for s in body["data"]["stations"]]
    return _multipart([
        ("session", "application/json", json.dumps(_split(body, "lengths")).encode()),
        ("lengths", "text/csv", _lengths_csv(body["data"]["lengths"], ids, list(order),
                                             **csv_kw)),
    ])


def _post(client, raw: bytes, ctype: str = CTYPE):
    return client.post("/v1/sessions", content=raw, headers={"Content-Type": ctype})


# --- equivalence with JSON -------------------------------------------------------------------


@pytest.mark.parametrize("order", [("B1", "B2", "B3", "B4"), ("B3", "B1", "B4", "B2")])
def test_csv_composes_exactly_the_json_session(network, order):
    body = _selfcal(network)
    raw = _selfcal_multipart(body, order=order, bom=True, newline="\r\n")
    composed = compose_session(raw, CTYPE)
    assert composed == body
    assert composed["data"]["lengths"][4][2] is None  # empty cell = missing reading
    assert parse_upload(raw, CTYPE) == parse_upload(json.dumps(body).encode(), "application/json")


def test_csv_selfcal_gives_the_same_calibration_as_json(client, network, monkeypatch):
    import service.reports

    def no_report(*_args, **_kwargs):  # reports are not under test here, and slow (PDF)
        return {"stub": True}, []

    monkeypatch.setattr(service.reports, "render_job_report", no_report)
    monkeypatch.setattr(service.reports, "render_version_report", no_report)
    body = _selfcal(network)
    raw = _selfcal_multipart(body)
    results = []
    for content, ctype in ((json.dumps(body).encode(), "application/json"), (raw, CTYPE)):
        r = _post(client, content, ctype)
        assert r.status_code == 202, r.text
        job_id = r.json()["job"]["id"]
        assert execute_job(job_id, "test") == "succeeded"  # worker re-parses the stored body
        results.append(client.get(f"/v1/jobs/{job_id}/result").json()["result"])
    a, b = results
    for key in ("stations", "home", "dead_paths"):
        np.testing.assert_allclose(np.array(b[key], float), np.array(a[key], float),
                                   rtol=0, atol=1e-9)
    assert b["variance_factor"] == pytest.approx(a["variance_factor"], rel=1e-9)
    versions = client.get(f"/v1/networks/{network}/versions").json()
    items = versions["items"] if isinstance(versions, dict) else versions
    assert len(items) == 2


def test_raw_multipart_body_is_kept_verbatim(client, network):
    raw = _selfcal_multipart(_selfcal(network))
    r = _post(client, raw)
    assert r.status_code == 202, r.text
    sid = r.json()["session_id"]
    assert r.json()["sha256"] == hashlib.sha256(raw).hexdigest()
    got = client.get(f"/v1/sessions/{sid}/raw")
    assert got.content == raw
    assert got.headers["content-type"] == CTYPE  # boundary kept: the body parses again
    meta = client.get(f"/v1/sessions/{sid}").json()
    assert meta["content_type"] == CTYPE and meta["size_bytes"] == len(raw)


def test_an_ordinary_http_client_form_upload_is_accepted(client, network):
    """httpx builds the body (its own boundary), as curl -F or a browser would."""
    body = _selfcal(network)
    ids = [s["id"] for s in body["data"]["stations"]]
    files = {"session": ("meta.json", json.dumps(_split(body, "lengths")), "application/json"),
             "lengths": ("lengths.csv", _lengths_csv(body["data"]["lengths"], ids, ids),
                         "text/csv")}
    r = client.post("/v1/sessions", files=files)
    assert r.status_code == 202, r.text
    sid = r.json()["session_id"]
    meta = client.get(f"/v1/sessions/{sid}").json()
    assert meta["content_type"].startswith("multipart/form-data; boundary=")
    with unit_of_work() as db:
        stored = db.get(MeasurementSession, sid)
        assert compose_session(stored.raw, stored.content_type) == body


def test_absolute_table_and_measure_lengths(network):
    body = _selfcal(network)
    ids = [s["id"] for s in body["data"]["stations"]]
    absolute = [[None if v is None else v + 2500.0 for v in row] for row in body["data"]["lengths"]]
    body["data"]["absolute"] = absolute
    raw = _multipart([
        ("session", None, json.dumps(_split(body, "lengths", "absolute")).encode()),
        ("absolute", "text/plain", _lengths_csv(absolute, ids, ["B4", "B3", "B2", "B1"])),
        ("lengths", None, _lengths_csv(body["data"]["lengths"], ids, ids)),
    ])
    assert compose_session(raw, CTYPE) == body

    measure = {"network_id": network, "kind": "multilateration.measure",
               "measured_at": "2026-12-02T09:00:00Z", "operator": "test",
               "data": {"station_ids": ["S2", "S1", "S3", "S4"], "sigma": 0.001,
                        "lengths": [[1.0, 2.0, None, 4.5], [-1.25, 0.0, 3.0, 1e3]]}}
    raw = _multipart([("session", "application/json",
                       json.dumps(_split(measure, "lengths")).encode()),
                      ("lengths", "text/csv", _lengths_csv(measure["data"]["lengths"],
                                                           ["S2", "S1", "S3", "S4"],
                                                           ["S1", "S2", "S3", "S4"]))])
    assert compose_session(raw, CTYPE) == measure


def _wmps_orientation() -> dict:
    return {"network_id": "w", "kind": "wmps.orientation", "measured_at": "2026-12-02T08:00:00Z",
            "operator": "test",
            "data": {"transmitters": [{"id": "T.a", "planes": [[1, 0, 0, 0], [0, 1, 0, 0]]},
                                      {"id": "T2", "planes": [[1, 0, 0, 1], [0, 1, 0, 1]]}],
                     "receivers": [{"id": "R1", "control_point": {"coordinates": [1, 2, 3],
                                                                  "sigma": 0.01}}],
                     "sigma_angle": 1e-5}}


def test_angles_table_fills_receivers_in_row_order_merged_by_id():
    meta = _wmps_orientation()
    csv_text = (b"receiver_id,T2.1,T.a.0,T.a.1,T2.0\n"
                b"R0,0.5,1.25,,2\n"
                b"R1,6.0,3.5,4.0,5.5\n")
    got = compose_session(_multipart([("session", None, json.dumps(meta).encode()),
                                      ("angles", "text/csv", csv_text)]), CTYPE)
    assert got["data"]["receivers"] == [
        {"id": "R0", "angles": [[1.25, None], [2.0, 0.5]]},
        {"id": "R1", "control_point": {"coordinates": [1, 2, 3], "sigma": 0.01},
         "angles": [[3.5, 4.0], [5.5, 6.0]]},
    ]
    measure = {**meta, "kind": "wmps.measure",
               "data": {"transmitter_ids": ["T.a", "T2"], "weighting": "unweighted",
                        "sigma_angle": 1e-5}}
    got = compose_session(_multipart([("session", None, json.dumps(measure).encode()),
                                      ("angles", "text/csv", csv_text)]), CTYPE)
    assert [r["id"] for r in got["data"]["receivers"]] == ["R0", "R1"]
    assert parse_upload(json.dumps(got).encode(), "application/json").data.receivers[1].angles \
        == [(3.5, 4.0), (5.5, 6.0)]


@pytest.mark.parametrize(("csv_text", "field", "reason"), [
    ("receiver_id,T.a.0,T.a.1,T2.0,T3.1\nR1,1,2,3,4\n", "angles.csv: row 1, column T3.1",
     "unknown_transmitter"),
    ("receiver_id,T.a.0,T.a.1,T2.0,T2.2\nR1,1,2,3,4\n", "angles.csv: row 1, column T2.2",
     "unknown_column"),
    ("receiver_id,T.a.0,T.a.1,T2.0\nR1,1,2,3\n", "angles.csv: column T2.1", "missing_column"),
    ("receiver_id,T.a.0,T.a.1,T2.0,T2.1\nR 1,1,2,3,4\nR1,1,2,3,4\n",
     "angles.csv: row 2, column receiver_id", "invalid_id"),
    ("receiver_id,T.a.0,T.a.1,T2.0,T2.1\nR9,1,2,3,4\n", "angles.csv", "missing_row"),
])
def test_angles_table_errors(csv_text, field, reason):
    raw = _multipart([("session", None, json.dumps(_wmps_orientation()).encode()),
                      ("angles", None, csv_text.encode())])
    with pytest.raises(TableError) as exc:
        compose_session(raw, CTYPE)
    assert (field, reason) in {(e["field"], e["reason"]) for e in exc.value.errors}


# --- errors through the API: precise problems, nothing stored ---------------------------------

_HEADER = "target,B1,B2,B3,B4\n"
_ROW = "P{j},1.0,2.0,3.0,4.0\n"
_GOOD_ROWS = "".join(_ROW.format(j=j) for j in range(1, 12))


@pytest.mark.parametrize(("csv_text", "field", "reason"), [
    (_HEADER + _GOOD_ROWS + "P12,1.0,2.0,abc,4.0\n", "lengths.csv: row 13, column B3",
     "not_a_number"),
    (_HEADER + "P1,1.0,2.0,3.0,4.0,\n" + _GOOD_ROWS, "lengths.csv: row 2", "ragged_row"),
    (_HEADER + "P1,1.0,NaN,3.0,4.0\n", "lengths.csv: row 2, column B2", "non_finite"),
    (_HEADER + "P1,1.0,2.0,-inf,4.0\n", "lengths.csv: row 2, column B3", "non_finite"),
    (_HEADER + "P1,1.0,2.0,1e400,4.0\n", "lengths.csv: row 2, column B3", "non_finite"),
    (_HEADER + "P1,1,5,2,5,3,5,4,5\n", "lengths.csv: row 2", "ragged_row"),
    (_HEADER + "P1,\"1,5\",2.0,3.0,4.0\n", "lengths.csv: row 2, column B1", "not_a_number"),
    (_HEADER + "P1,1_000,2.0,3.0,4.0\n", "lengths.csv: row 2, column B1", "not_a_number"),
    ("target,B1,B2,B9,B4\n" + _GOOD_ROWS, "lengths.csv: row 1, column B9", "unknown_station"),
    ("target,B1,B2,B9,B4\n" + _GOOD_ROWS, "lengths.csv: column B3", "missing_column"),
    ("target,B1,B2,B4\n" + "P1,1,2,3\n", "lengths.csv: column B3", "missing_column"),
    ("target,B1,B2,B2,B3,B4\n", "lengths.csv: row 1, column B2", "duplicate_column"),
    ("point,B1,B2,B3,B4\n" + _GOOD_ROWS, "lengths.csv: row 1, column 1", "bad_header"),
    ("target;B1;B2;B3;B4\nP1;1;2;3;4\n", "lengths.csv: row 1", "wrong_delimiter"),
    ("# only a comment\n", "lengths.csv", "missing_header"),
    (_HEADER, "lengths.csv", "empty_table"),
    (_HEADER + ",1.0,2.0,3.0,4.0\n", "lengths.csv: row 2, column target", "missing_label"),
    (_HEADER + _GOOD_ROWS + "P3,1,2,3,4\n", "lengths.csv: row 13, column target",
     "duplicate_label"),
    (_HEADER + "P1,\"1.0,2.0,3.0,4.0\n", "lengths.csv: row 2", "malformed_csv"),
])
def test_csv_errors_name_row_and_column_and_store_nothing(client, network, csv_text, field,
                                                          reason):
    meta = _split(_selfcal(network), "lengths")
    before = _counts()
    r = _post(client, _multipart([("session", "application/json", json.dumps(meta).encode()),
                                  ("lengths", "text/csv", csv_text.encode())]))
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    errs = {(e["field"], e["reason"]) for e in r.json()["errors"]}
    assert (field, reason) in errs, r.json()
    assert field in r.json()["detail"]
    assert _counts() == before


def test_all_bad_cells_are_reported_at_once(client, network):
    meta = _split(_selfcal(network), "lengths")
    text = _HEADER + "P1,x,2,3,4\nP2,1,2,3,4\nP3,1,2,inf,y\n"
    r = _post(client, _multipart([("session", None, json.dumps(meta).encode()),
                                  ("lengths", None, text.encode())]))
    assert [(e["field"], e["reason"]) for e in r.json()["errors"]] == [
        ("lengths.csv: row 2, column B1", "not_a_number"),
        ("lengths.csv: row 4, column B3", "non_finite"),
        ("lengths.csv: row 4, column B4", "not_a_number")]


def test_invalid_utf8_is_named_by_row(client, network):
    meta = _split(_selfcal(network), "lengths")
    text = (_HEADER + "P1,1,2,3,4\nP\xe9,1,2,3,4\n").encode("latin-1")
    r = _post(client, _multipart([("session", None, json.dumps(meta).encode()),
                                  ("lengths", None, text)]))
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] == "lengths.csv: row 3"
    assert r.json()["errors"][0]["reason"] == "not_utf8"


def _envelope_cases(network: str) -> list[tuple[bytes, str, str, str]]:
    body = _selfcal(network)
    ids = ["B1", "B2", "B3", "B4"]
    meta = json.dumps(_split(body, "lengths")).encode()
    table = _lengths_csv(body["data"]["lengths"], ids, ids)
    return [
        (_multipart([("lengths", None, table)]), CTYPE, "session", "missing_part"),
        (_multipart([("session", None, meta), ("lengths", None, table), ("lengths", None, table)]),
         CTYPE, "lengths", "duplicate_part"),
        (_multipart([("session", None, meta), ("angles", None, table)]), CTYPE, "angles",
         "unknown_part"),
        (_multipart([("session", None, json.dumps(body).encode()), ("lengths", None, table)]),
         CTYPE, "lengths.csv", "duplicate_table"),
        (_multipart([("session", "text/csv", meta), ("lengths", None, table)]), CTYPE,
         "session", "unsupported_media_type"),
        (_multipart([("session", None, meta[:-5]), ("lengths", None, table)]), CTYPE,
         "session", "json_invalid"),
        (_multipart([("session", None, meta), ("lengths", "text/csv; charset=latin-1", table)]),
         CTYPE, "lengths.csv", "unsupported_charset"),
        (_multipart([("session", None, meta), ("lengths", None, table)])[:-20], CTYPE, "body",
         "malformed_multipart"),
        (b"garbage", CTYPE, "body", "malformed_multipart"),
        (_multipart([("session", None, meta)]), "multipart/form-data", "Content-Type",
         "missing_boundary"),
        (_multipart([("session", None, meta)], boundary="b" * 80),
         "multipart/form-data; boundary=" + "b" * 80, "Content-Type", "missing_boundary"),
        (_multipart([("session", None, meta)]), CTYPE + "; note=" + "x" * 250, "Content-Type",
         "too_long"),
        (_multipart([("session", None, meta)]), CTYPE, "data.lengths", "missing"),
    ]


def test_envelope_errors_are_precise_and_store_nothing(client, network):
    for raw, ctype, field, reason in _envelope_cases(network):
        before = _counts()
        r = _post(client, raw, ctype)
        assert r.status_code == 422, (field, reason, r.text)
        errs = {(e["field"], e["reason"]) for e in r.json()["errors"]}
        assert (field, reason) in errs, (field, reason, r.json())
        assert _counts() == before


@pytest.mark.parametrize(("change", "field", "reason"), [
    (lambda b: b.update(operator=""), "operator", "string_too_short"),
    (lambda b: b["data"].update(sigma=-1.0), "data.sigma", "greater_than"),
    (lambda b: b["data"].update(sigma=float("nan")), "data.sigma", "finite_number"),
    (lambda b: b.update(network_id="no-such-cell"), "network_id", "unknown_network"),
    (lambda b: b.update(kind="multilateration.nonsense"), "kind", "union_tag_invalid"),
    (lambda b: b["data"]["lengths"].__setitem__(3, [1.0, 2.0, 3.0]), "data.lengths[3]", "shape"),
    (lambda b: b["data"]["stations"][0].update(nominal=[1.0, 2.0]),
     "data.stations[0].nominal[2]", "missing"),
])
def test_model_errors_are_the_same_as_for_json(client, network, change, field, reason):
    body = _selfcal(network)
    change(body)
    via_json = client.post("/v1/sessions", content=json.dumps(body).encode(),
                           headers={"Content-Type": "application/json"})
    ids = ["B1", "B2", "B3", "B4"]
    rows = body["data"]["lengths"]
    if len(rows[3]) == 3:  # a short row in CSV is a ragged row, not a model error: keep it JSON
        parts = [("session", None, json.dumps(body).encode())]
    else:
        parts = [("session", None, json.dumps(_split(body, "lengths")).encode()),
                 ("lengths", None, _lengths_csv(rows, ids, ids[::-1]))]
    before = _counts()
    via_csv = _post(client, _multipart(parts))
    assert via_csv.status_code == via_json.status_code, via_csv.text
    assert (field, reason) in {(e["field"], e["reason"]) for e in via_csv.json()["errors"]}
    assert via_csv.json()["errors"] == via_json.json()["errors"]
    assert _counts() == before


def test_oversized_multipart_and_plain_csv_are_refused(client, network):
    from service.settings import get_settings

    limit = get_settings().max_body_bytes
    body = _selfcal(network)
    big = _multipart([("session", None, json.dumps(_split(body, "lengths")).encode()),
                      ("lengths", "text/csv", b"#" * (limit + 1))])
    before = _counts()
    r = _post(client, big)
    assert r.status_code == 413 and r.json()["errors"][0]["field"] == "body"
    r = _post(client, b"target,B1\nP1,1\n", "text/csv")
    assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]
    assert _counts() == before


def _measure_meta(network: str, stations: int = 4) -> bytes:
    return json.dumps({"network_id": network, "kind": "multilateration.measure",
                       "measured_at": "2026-12-01T08:00:00Z", "operator": "test",
                       "data": {"station_ids": [f"B{i + 1}" for i in range(stations)],
                                "sigma": 0.001}}).encode()


def test_a_table_of_too_many_cells_is_refused_before_its_cells_are_read(client, network):
    from schemas.budgets import MAX_CELLS

    ids = [f"B{i + 1}" for i in range(64)]
    rows = MAX_CELLS // 64 + 1
    text = "target," + ",".join(ids) + "\n" + "".join(f"{j:x}," + "," * 63 + "\n"
                                                    for j in range(rows))
    before = _counts()
    r = _post(client, _multipart([("session", None, _measure_meta(network, 64)),
                                  ("lengths", "text/csv", text.encode())]))
    assert r.status_code == 422, r.text[:300]
    assert r.json()["errors"] == [{"field": "lengths.csv", "reason": "too_many_cells",
                                   "message": f"{rows:,} rows x 64 columns is more than "
                                              f"{MAX_CELLS:,} readings in one table; split "
                                              "the session"}]
    assert _counts() == before


def test_model_errors_of_a_large_csv_table_are_capped_and_counted(client, network):
    """Numbers the CSV reader accepts but the models refuse (beyond +-1e9 length units)
    are listed like those of a JSON table: the first 100, then the count of the rest."""
    from schemas.budgets import MAX_ERRORS

    rows = 30_000
    text = _HEADER + "".join(f"P{j},1e300,2,-1e300,4\n" for j in range(rows))
    before = _counts()
    r = _post(client, _multipart([("session", None, _measure_meta(network)),
                                  ("lengths", "text/csv", text.encode())]))
    assert r.status_code == 422, r.text[:300]
    errors = r.json()["errors"]
    assert len(r.content) < 100_000 and len(errors) == MAX_ERRORS + 1
    assert [(e["field"], e["reason"]) for e in errors[:2]] == [
        ("data.lengths[0][0]", "less_than_equal"), ("data.lengths[0][2]", "greater_than_equal")]
    assert errors[-1]["reason"] == "more_errors"
    assert f"{2 * rows - MAX_ERRORS:,} more errors" in errors[-1]["message"]
    assert _counts() == before


def test_openapi_documents_the_multipart_form(client):
    spec = client.get("/openapi.json").json()
    content = spec["paths"]["/v1/sessions"]["post"]["requestBody"]["content"]
    assert set(content["multipart/form-data"]["schema"]["properties"]) >= {"session", "lengths"}
