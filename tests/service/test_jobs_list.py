"""GET /v1/jobs pages like the other lists ({items, next_cursor}, newest first) and refuses
an unknown status or a malformed cursor with a problem naming the field."""

from __future__ import annotations

import numpy as np

from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _upload(client, network, seed):
    rng = np.random.default_rng(seed)
    st, home, tg = selfcal_truth(rng, m=12)
    r = client.post("/v1/sessions", json=selfcal_upload(
        network, relative_lengths(st, home, tg, 0.001, rng), 0.001))
    assert r.status_code == 202, r.text
    return r.json()["job"]["id"]


def test_jobs_page_with_a_cursor(client, network):
    ids = [_upload(client, network, s) for s in range(3)]
    p1 = client.get("/v1/jobs", params={"limit": 2, "network_id": network}).json()
    assert len(p1["items"]) == 2 and p1["next_cursor"]
    p2 = client.get("/v1/jobs", params={"limit": 2, "network_id": network,
                                        "cursor": p1["next_cursor"]}).json()
    assert len(p2["items"]) == 1 and p2["next_cursor"] is None
    seen = [j["id"] for j in p1["items"] + p2["items"]]
    assert sorted(seen) == sorted(ids) and len(set(seen)) == 3
    queued = client.get("/v1/jobs", params={"status": "queued"}).json()["items"]
    assert {j["id"] for j in queued} == set(ids)


def test_unknown_status_and_bad_cursor_are_422(client, network):
    r = client.get("/v1/jobs", params={"status": "banana"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "query.status", r.json()
    r = client.get("/v1/jobs", params={"cursor": "not-a-cursor"})
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0] == {"field": "cursor", "reason": "bad_cursor",
                                     "message": r.json()["errors"][0]["message"]}
