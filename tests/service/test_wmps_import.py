"""wmps.import registers known transmitter poses as a candidate version (same review path as
an orientation job) that wmps.measure then uses; orientation jobs take repeated scans and
per-observation sigmas; plane rejection is a session option."""

from __future__ import annotations

import numpy as np

from metrology.wmps import Transmitter, rotation_to_vector
from tests.service.test_job_flows import _approve_and_activate, _run
from tests.support.wmps_sessions import independent_network, measure_upload, orientation_upload


def _import_body(network: str, P, R, T, *, covariance: bool, rotation_matrix: bool = False):
    trs = []
    for i in range(len(P)):
        pose = ({"rotation_matrix": R[i].tolist()} if rotation_matrix
                else {"rotation_vector": rotation_to_vector(R[i]).tolist()})
        tr = {"id": f"T{i + 1}", "planes": P[i].tolist(),
              "pose": {**pose, "translation": T[i].tolist()}}
        if covariance:
            tr["covariance"] = np.diag([1e-10] * 3 + [1e-4] * 3).tolist()  # rad^2, mm^2
        trs.append(tr)
    return {"network_id": network, "kind": "wmps.import", "measured_at": "2026-12-01T08:00:00Z",
            "operator": "test",
            "data": {"transmitters": trs,
                     "source": {"vendor": "ACME metrology", "certificate_id": "CAL-2026-0042"},
                     **({"covariance_dof": 40} if covariance else {})}}


def test_import_review_activate_then_measure(client):
    assert client.post("/v1/networks", json={"id": "wm-imp", "name": "hall",
                                             "kind": "wmps"}).status_code == 201
    P, R, T = independent_network(np.random.default_rng(3), 4)
    job = _run(client, _import_body("wm-imp", P, R, T, covariance=True, rotation_matrix=True))
    assert job["status"] == "succeeded", job
    res = client.get(f"/v1/jobs/{job['id']}/result").json()
    assert res["calibration_version"]["number"] == 1
    ver = client.get("/v1/networks/wm-imp/versions/1").json()
    assert ver["status"] == "candidate" and ver["kind"] == "wmps.import"
    # a candidate is not usable until reviewed: same gate as an orientation version
    trs = [Transmitter(P[i], R[i], T[i]) for i in range(4)]
    _, body = measure_upload("wm-imp", trs, np.random.default_rng(5), n_points=60)
    assert client.post("/v1/sessions", json=body).status_code == 422
    _approve_and_activate(client, "wm-imp", 1)
    pts, body = measure_upload("wm-imp", trs, np.random.default_rng(5), n_points=60)
    body["data"]["reject_planes"] = False
    job = _run(client, body)
    assert job["status"] == "succeeded", job
    out = client.get(f"/v1/jobs/{job['id']}/result").json()["result"]
    assert out["calibration_version"]["number"] == 1
    assert out["outlier_rejection"] is False and not np.any(out["rejected"])
    assert out["includes_calibration_covariance"] is True
    cov = out["coverage"]
    assert cov["probability"] == 0.95 and len(cov["k"]) == 60
    assert all(2.7955 < k < 3.5 for k in cov["k"])  # F-based, above chi-square's 2.796
    est, C = np.array(out["positions"]), np.array(out["covariance"])
    m2 = np.einsum("ki,kij,kj->k", est - pts, np.linalg.inv(C), est - pts)
    assert np.mean(m2 <= np.array(cov["k"]) ** 2) > 0.85


def test_import_without_covariance_warns_and_bad_covariance_is_refused(client):
    client.post("/v1/networks", json={"id": "wm-imp2", "name": "hall", "kind": "wmps"})
    P, R, T = independent_network(np.random.default_rng(4), 2)
    job = _run(client, _import_body("wm-imp2", P, R, T, covariance=False))
    assert job["status"] == "succeeded", job
    rep = client.get(f"/v1/jobs/{job['id']}/report").json()
    sig = next(c for c in rep["checks"] if c["id"] == "parameter_sigmas")
    assert sig["status"] == "warn" and "no covariance" in sig["reason"]
    body = _import_body("wm-imp2", P, R, T, covariance=True)
    body["data"]["transmitters"][0]["covariance"][0][0] = -1.0
    job = _run(client, body)
    assert job["status"] == "failed" and "positive semi-definite" in str(job["error"])


def test_orientation_with_repeated_scans_and_per_observation_sigma(client):
    client.post("/v1/networks", json={"id": "wm-or", "name": "hall", "kind": "wmps"})
    rng = np.random.default_rng(8)
    _, body = orientation_upload("wm-or", seed=4)
    s = body["data"]["sigma_angle"]
    for r in body["data"]["receivers"][-6:]:  # free receivers: 4 scans each, own sigma
        a = np.array([[np.nan if v is None else v for v in pair] for pair in r.pop("angles")])
        scans = a[None] + rng.normal(0, s, (4, *a.shape))
        r["scans"] = [[[None if np.isnan(v) else float(v) for v in pair] for pair in one]
                      for one in scans]
        r["sigma"] = [[s, s] for _ in a]
    job = _run(client, body)
    assert job["status"] == "succeeded", job
    res = client.get(f"/v1/jobs/{job['id']}/result").json()["result"]
    n = np.array(res["observations"]["n_scans"])
    assert n[-6:].min() >= 4 and n[:-6].max() == 1
    assert res["global_test"]["passed"]
    bad = dict(body)
    bad["data"] = {**body["data"], "receivers": [{"id": "X", "angles": None}]}
    assert client.post("/v1/sessions", json=bad).status_code == 422
