"""Large uploads are validated in the parser process (the API's event loop keeps serving):
the same answers as inline validation, valid or not, and nothing half-stored."""

from __future__ import annotations

import json

import numpy as np

from service.api import parsing
from tests.service.test_uploads import _counts
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _body(network: str, m: int) -> dict:
    """4 stations x m targets; without data snooping, whose joint tests of a 4-station
    network's targets (local redundancy 1) the work budget limits to a few hundred."""
    rng = np.random.default_rng(4)
    st, home, tg = selfcal_truth(rng, m=m)
    return selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001,
                          nominal=st, reject_outliers=False)


def test_a_large_upload_is_validated_out_of_process(client, network, monkeypatch):
    # the largest self-calibration the work budget accepts is below the inline limit, so
    # the limit is lowered here: what is tested is the route through the parser process
    monkeypatch.setattr(parsing, "INLINE_LIMIT", 32 * 1024)
    body = _body(network, 700)
    raw = json.dumps(body).encode()
    assert len(raw) > parsing.INLINE_LIMIT
    r = client.post("/v1/sessions", content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 202, r.text
    assert parsing._pool is not None  # it went through the parser process
    assert client.get(f"/v1/sessions/{r.json()['session_id']}/raw").content == raw
    # an error deep inside a large body is named exactly, and nothing is stored
    body["data"]["lengths"][543][2] = "x"
    before = _counts()
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 422
    assert r.headers["content-type"].startswith("application/problem+json")
    assert "data.lengths[543][2]" in {e["field"] for e in r.json()["errors"]}, r.json()
    assert _counts() == before


def test_validation_in_the_parser_process_equals_inline(network):
    body = _body(network, 30)
    body["data"]["sigma"] = -1
    raw = json.dumps(body).encode()
    inline = parsing.validate(raw, "application/json")
    pooled = parsing._get_pool().submit(parsing.validate, raw, "application/json").result()
    assert inline == pooled and inline[0] is None
    assert ("data.sigma", "greater_than") in {(e["field"], e["reason"]) for e in pooled[1]}
