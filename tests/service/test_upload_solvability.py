"""Counts that make a self-calibration unsolvable answer 422 at upload, naming the reason
(nothing is stored); a session at the counting limit is accepted."""

from __future__ import annotations

import numpy as np
import pytest

from tests.service.test_uploads import _counts
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _lengths(m: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    st, home, tg = selfcal_truth(rng, m=m)
    return relative_lengths(st, home, tg, 0.001, rng)


def _post(client, network, lengths, **kw):
    before = _counts()
    r = client.post("/v1/sessions", json=selfcal_upload(network, lengths, 0.001, **kw))
    return r, before


@pytest.mark.parametrize(("lengths", "field", "reason"), [
    (_lengths(12)[:, :3], "data.stations", "too_few_stations"),
    (_lengths(8), "data.lengths", "too_few_targets"),  # 4 stations need 9 targets
    (np.where(np.arange(4) < 2, _lengths(12), np.nan), "data.lengths[0]", "too_few_readings"),
])
def test_unsolvable_counts_answer_422_naming_the_reason(client, network, lengths, field,
                                                         reason):
    r, before = _post(client, network, lengths)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert (field, reason) in {(e["field"], e["reason"]) for e in r.json()["errors"]}, r.json()
    assert _counts() == before


def test_too_few_readings_overall_is_under_determined(client, network):
    # 4 stations x 10 targets = 40 readings for 39 unknowns; two missing readings make it 38
    L = _lengths(10)
    L[0, 0] = L[1, 1] = np.nan
    r, before = _post(client, network, L)
    assert r.status_code == 422, r.text
    errs = {(e["field"], e["reason"]) for e in r.json()["errors"]}
    assert ("data.lengths", "under_determined") in errs, r.json()
    assert _counts() == before
    # the same with one missing reading (39 readings for 39 unknowns) is accepted
    L = _lengths(10)
    L[0, 0] = np.nan
    r, _ = _post(client, network, L)
    assert r.status_code == 202, r.text
