"""Same upload, same output bytes: the job's random seed derives from the session's SHA-256
(unless the session gives one), so two jobs of one upload agree bit for bit and replay
recomputes a version exactly."""

from __future__ import annotations

import json

import numpy as np

from service.usecases.jobs import execute_job
from service.usecases.replay import replay_network
from tests.support.sessions import relative_lengths, selfcal_upload


def _session_without_nominal(network: str) -> dict:
    # no nominal layout: the solver must start from random layouts (the seeded route)
    rng = np.random.default_rng(31)
    st = np.array([[0.0, 0, 0], [3000, 0, 0], [1500, 2598.1, 0], [1400, 900, -1000]])
    lo, hi = np.array([0.0, 0, 500]), np.array([3000.0, 3000, 3500])
    pts = lo + (hi - lo) * rng.random((16, 3))
    return selfcal_upload(network, relative_lengths(st, pts[0], pts[1:], 0.001, rng), 0.001)


def _run(client, raw: bytes, *, rerun: bool = False) -> tuple[dict, bytes]:
    r = client.post("/v1/sessions", content=raw, headers={"Content-Type": "application/json"},
                    params={"rerun": "true"} if rerun else None)
    assert r.status_code == 202, r.text
    job_id = r.json()["job"]["id"]
    assert execute_job(job_id, "test-worker") == "succeeded"
    res = client.get(f"/v1/jobs/{job_id}/result").json()
    return res, json.dumps(res["result"], sort_keys=True).encode()


def test_same_upload_gives_the_same_result_bytes_and_replays_bit_for_bit(client, network):
    raw = json.dumps(_session_without_nominal(network)).encode()
    _a, a_bytes = _run(client, raw)
    _b, b_bytes = _run(client, raw, rerun=True)  # a deliberate re-run of the same bytes
    assert a_bytes == b_bytes
    seeds = []
    for number in (1, 2):
        v = client.get(f"/v1/networks/{network}/versions/{number}").json()
        seeds.append(v["solver"]["settings"]["seed"])
    import hashlib

    assert seeds == [int(hashlib.sha256(raw).hexdigest()[:16], 16)] * 2
    rows = replay_network(network)
    assert [r["number"] for r in rows] == [1, 2]
    assert all(r["reproduced"] and r["identical"] for r in rows), rows


def test_a_given_seed_is_used(client, network):
    body = _session_without_nominal(network)
    body["data"]["options"] = {"seed": 12345}
    _run(client, json.dumps(body).encode())
    v = client.get(f"/v1/networks/{network}/versions/1").json()
    assert v["solver"]["settings"]["seed"] == 12345
