"""Whole job flows through the API and the same use case the workers run (in-process):
calibrate -> review -> activate -> measure with the active version, for both families."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from service.usecases.jobs import execute_job
from service.usecases.reports import render_report
from tests.support.jobs import run_upload
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload
from tests.support.wmps_sessions import measure_upload, orientation_upload

REVIEWER = {"X-Actor": "rita.reviewer", "X-Roles": "reviewer"}


_run = run_upload


def _approve_and_activate(client, network: str, number: int) -> None:
    base = f"/v1/networks/{network}/versions/{number}"
    r = client.post(base + "/approve", headers=REVIEWER,
                    json={"meaning": "reviewed residuals and uncertainties; approved for use"})
    assert r.status_code == 200, r.text
    r = client.post(base + "/activate", headers=REVIEWER, json={})
    assert r.status_code == 200, r.text


def test_multilateration_calibrate_approve_measure(client, network):
    rng = np.random.default_rng(21)
    st, home, tg = selfcal_truth(rng, m=25)
    body = selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001,
                          nominal=st + rng.uniform(-200, 200, st.shape))
    job = _run(client, body)
    assert job["status"] == "succeeded", job
    # a measurement needs an active version: refused before activation, with the field named
    pts = tg[:5] + 100.0
    d = np.linalg.norm(pts[:, None] - st[None], axis=2) - np.linalg.norm(home - st, axis=1)
    measure = {"network_id": network, "kind": "multilateration.measure",
               "measured_at": "2026-12-02T09:00:00Z", "operator": "test",
               "data": {"station_ids": ["B1", "B2", "B3", "B4"], "sigma": 0.001,
                        "lengths": (d + rng.normal(0, 0.001, d.shape)).tolist(),
                        "reference_points": [{"index": 0, "coordinates": pts[0].tolist(),
                                              "uncertainty": 0.001}]}}
    r = client.post("/v1/sessions", json=measure)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "data.calibration_version"
    # the version's report was rendered by the worker and stored with the version
    pdf = client.get(f"/v1/networks/{network}/versions/1/report.pdf")
    assert pdf.status_code == 200 and pdf.content.startswith(b"%PDF")  # stored-only route
    _approve_and_activate(client, network, 1)
    job = _run(client, measure)
    assert job["status"] == "succeeded", job
    res = client.get(f"/v1/jobs/{job['id']}/result").json()
    assert res["result"]["calibration_version"]["number"] == 1
    assert job["calibration_version_id"] == res["result"]["calibration_version"]["id"]
    est = np.array(res["result"]["points"])
    cov = np.array(res["result"]["covariance"])
    # truth is in the 3-2-1 frame already; Mahalanobis distances are chi^2(3)-sized
    m2 = np.einsum("ki,kij,kj->k", est - pts, np.linalg.inv(cov), est - pts)
    assert np.all(m2 < stats.chi2.ppf(0.9999, 3)), m2
    assert res["result"]["reference_checks"][0]["en"] < 1.5


def test_wmps_orientation_then_weighted_measurement(client):
    r = client.post("/v1/networks", json={"id": "wmps-1", "name": "iGPS hall", "kind": "wmps"})
    assert r.status_code == 201
    sc, body = orientation_upload("wmps-1", seed=4)
    job = _run(client, body)
    assert job["status"] == "succeeded", job
    res = client.get(f"/v1/jobs/{job['id']}/result").json()
    assert res["calibration_version"]["number"] == 1
    assert res["result"]["global_test"]["passed"]
    _approve_and_activate(client, "wmps-1", 1)

    pts, body = measure_upload("wmps-1", sc.transmitters_true, np.random.default_rng(9))
    job = _run(client, body)
    assert job["status"] == "succeeded", job
    out = client.get(f"/v1/jobs/{job['id']}/result").json()["result"]
    assert out["calibration_version"]["number"] == 1 and out["weighting"] == "dynamic-nearest"
    ok = np.array(out["status"]) == "ok"
    assert ok.mean() > 0.9
    est, cov = np.array(out["positions"])[ok], np.array(out["covariance"])[ok]
    m2 = np.einsum("ki,kij,kj->k", est - pts[ok], np.linalg.inv(cov), est - pts[ok])
    # covariance includes the calibration's: the errors are of the stated size
    assert np.median(m2) < 3 * stats.chi2.median(3), np.median(m2)
    assert out["weights"] is not None


def test_wrong_kind_for_network_is_refused(client, network):
    _, body = orientation_upload(network, seed=1)
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "kind"


def test_layout_planning_job_compares_layouts(client, network):
    """Planning needs no data: the nominal layout predicts smaller sigmas than a flat one."""
    from tests.support.sessions import NOMINAL_STATIONS

    rng = np.random.default_rng(5)
    targets = (np.array([0, 0, 500.0]) + 3000 * rng.random((20, 3))).tolist()

    def plan(stations) -> dict:
        body = {"network_id": network, "kind": "multilateration.plan",
                "measured_at": "2026-12-01T08:00:00Z", "operator": "planner",
                "data": {"stations": [{"id": f"B{i + 1}", "nominal": list(map(float, p))}
                                      for i, p in enumerate(stations)],
                         "targets": targets, "sigma": 0.001,
                         "volume": {"min": [0, 0, 500], "max": [3000, 3000, 3500],
                                    "step": 500}}}
        job = _run(client, body)
        assert job["status"] == "succeeded", job
        return client.get(f"/v1/jobs/{job['id']}/result").json()["result"]

    nominal = plan(NOMINAL_STATIONS)
    shallow = NOMINAL_STATIONS.copy()
    shallow[3, 2] = -20.0  # B4 close to the plane of B1..B3 (Table 2: z4 -> 0)
    flat = plan(shallow)
    assert flat["sum_of_variances"] > 5 * nominal["sum_of_variances"]
    assert nominal["pdop_map"] is not None and nominal["pdop_threshold"] == 1.5275
    assert client.get(f"/v1/networks/{network}/versions").json()["items"] == []  # no version


def _plan_body(network: str, stations, targets, **extra) -> dict:
    return {"network_id": network, "kind": "multilateration.plan",
            "measured_at": "2026-12-01T08:00:00Z", "operator": "planner",
            "data": {"stations": [{"id": f"B{i + 1}", "nominal": list(map(float, p))}
                                  for i, p in enumerate(stations)],
                     "targets": targets, "sigma": 0.001,
                     "volume": {"min": [0, 0, 500], "max": [3000, 3000, 3500], "step": 500},
                     **extra}}


def test_plan_with_alternatives_compares_them_in_one_job(client, network):
    """One plan session, three layouts: the result ranks them (nominal z4 first, Table 2),
    each alternative has its own full plan, and the report shows the side-by-side table."""
    from tests.support.sessions import NOMINAL_STATIONS

    rng = np.random.default_rng(5)
    targets = (np.array([0, 0, 500.0]) + 3000 * rng.random((20, 3))).tolist()
    shallow, deep = NOMINAL_STATIONS.copy(), NOMINAL_STATIONS.copy()
    shallow[3, 2], deep[3, 2] = -200.0, -4000.0

    def alt(name, S):
        return {"name": name, "stations": [{"id": f"S{i + 1}", "nominal": list(map(float, p))}
                                           for i, p in enumerate(S)]}

    body = _plan_body(network, shallow, targets, layout_name="z4 -200",
                      alternatives=[alt("nominal", NOMINAL_STATIONS), alt("z4 -4000", deep)])
    job = _run(client, body)
    assert job["status"] == "succeeded", job
    res = client.get(f"/v1/jobs/{job['id']}/result").json()["result"]
    cmp = res["comparison"]
    assert cmp["criterion"] == "sum_of_variances" and cmp["ranking"][0] == "nominal"
    rows = {r["name"]: r for r in cmp["rows"]}
    assert rows["z4 -200"]["sum_of_variances"] == pytest.approx(res["sum_of_variances"])
    assert rows["z4 -200"]["sum_of_variances"] > 1.5 * rows["nominal"]["sum_of_variances"]
    assert [a["name"] for a in res["alternatives"]] == ["nominal", "z4 -4000"]
    assert res["alternatives"][0]["sum_of_variances"] == pytest.approx(
        rows["nominal"]["sum_of_variances"])
    assert res["alternatives"][0]["station_ids"] == ["S1", "S2", "S3", "S4"]
    rep = client.get(f"/v1/jobs/{job['id']}/report.json").json()
    table = next(t for t in rep["tables"] if t["id"] == "layout_comparison")
    assert [r["name"] for r in table["rows"]] == cmp["ranking"]
    assert rep["summary"]["best_layout"] == "nominal"
    html = client.get(f"/v1/jobs/{job['id']}/report.html").text
    assert "Layouts side by side" in html and "z4 -4000" in html
    assert 'id="plot-layout_comparison"' in html
    assert not any("could not be drawn" in n for n in rep["notes"]), rep["notes"]


def test_plan_alternatives_are_validated_and_a_degenerate_one_is_reported(client, network):
    from tests.support.sessions import NOMINAL_STATIONS

    rng = np.random.default_rng(6)
    targets = (np.array([0, 0, 500.0]) + 3000 * rng.random((20, 3))).tolist()
    three = [{"name": "three", "stations": [{"id": f"S{i}", "nominal": [i * 100.0, 0, 0]}
                                            for i in range(3)]}]
    r = client.post("/v1/sessions", json=_plan_body(network, NOMINAL_STATIONS, targets,
                                                    alternatives=three))
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"].startswith("data.alternatives[0].stations")
    dup = [{"name": "planned", "stations": [{"id": f"S{i}", "nominal": list(map(float, p))}
                                            for i, p in enumerate(NOMINAL_STATIONS)]}]
    r = client.post("/v1/sessions", json=_plan_body(network, NOMINAL_STATIONS, targets,
                                                    alternatives=dup))
    assert r.status_code == 422 and "already used" in r.text
    flat = NOMINAL_STATIONS.copy()
    flat[3, 2] = 0.0  # coplanar: cannot be self-calibrated
    ok = [{"name": "flat", "stations": [{"id": f"S{i}", "nominal": list(map(float, p))}
                                         for i, p in enumerate(flat)]}]
    job = _run(client, _plan_body(network, NOMINAL_STATIONS, targets, alternatives=ok))
    assert job["status"] == "succeeded", job
    res = client.get(f"/v1/jobs/{job['id']}/result").json()["result"]
    row = next(r for r in res["comparison"]["rows"] if r["name"] == "flat")
    assert row["status"] == "degenerate" and row["reason"] == "ill_conditioned"
    assert res["alternatives"][0]["status"] == "degenerate"
    assert "singular" in res["alternatives"][0]["message"]
    assert res["comparison"]["ranking"] == ["planned"]
    rep = client.get(f"/v1/jobs/{job['id']}/report.json").json()
    table = next(t for t in rep["tables"] if t["id"] == "layout_comparison")
    assert [r["name"] for r in table["rows"]] == ["planned", "flat"]
    assert table["rows"][1]["status"] == "degenerate: ill_conditioned"
    # a degenerate *main* layout fails the job as it does without alternatives
    good = [{"name": "good", "stations": [{"id": f"S{i}", "nominal": list(map(float, p))}
                                           for i, p in enumerate(NOMINAL_STATIONS)]}]
    for alternatives in (good, ok):
        job = _run(client, _plan_body(network, flat, targets, alternatives=alternatives))
        assert job["status"] == "failed", job
        assert job["error"]["field"] == "data.stations[].nominal", job["error"]
        assert job["error"]["reason"] == "ill_conditioned", job["error"]


def test_calibration_history_replays_from_the_verbatim_sessions(client, network):
    from service.usecases.replay import replay_network
    from tests.support.tamper import tamper

    rng = np.random.default_rng(8)
    for _ in range(2):
        st, home, tg = selfcal_truth(rng, m=15)
        job = _run(client, selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng),
                                          0.001, nominal=st))
        assert job["status"] == "succeeded"
    wm = client.post("/v1/networks", json={"id": "wm", "name": "w", "kind": "wmps"})
    assert wm.status_code == 201
    assert _run(client, orientation_upload("wm", seed=2)[1])["status"] == "succeeded"
    rows = replay_network(network) + replay_network("wm")
    assert [r["number"] for r in rows] == [1, 2, 1]
    assert all(r["inputs_intact"] and r["reproduced"] for r in rows), rows
    # a stored session whose bytes were changed behind the guards is caught
    tamper("sessions", "UPDATE sessions SET raw = :b WHERE id = (SELECT id FROM sessions "
           "WHERE network_id = :n ORDER BY uploaded_at LIMIT 1)", b=b"{}", n=network)
    first = replay_network(network)[0]
    assert not first["inputs_intact"] and not first["reproduced"]


def test_stored_sessions_cannot_be_changed_or_deleted(client, network):
    import pytest
    from sqlalchemy import text
    from sqlalchemy.exc import DBAPIError

    from service.db.engine import unit_of_work

    rng = np.random.default_rng(3)
    st, home, tg = selfcal_truth(rng, m=12)
    body = selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001)
    sid = client.post("/v1/sessions", json=body).json()["session_id"]
    for sql in ("UPDATE sessions SET raw = :b WHERE id = :i",
                "UPDATE sessions SET sha256 = 'x' WHERE id = :i",
                "DELETE FROM sessions WHERE id = :i"):
        with pytest.raises(DBAPIError, match="verbatim"), unit_of_work() as db:
            db.execute(text(sql), {"b": b"{}", "i": sid})


def test_a_home_start_value_gives_the_same_calibration(client, network):
    rng = np.random.default_rng(31)
    st, home, tg = selfcal_truth(rng, m=20)
    lengths = relative_lengths(st, home, tg, 0.001, rng)
    start = st + rng.uniform(-200, 200, st.shape)
    results = []
    for h in (None, home + rng.uniform(-100, 100, 3)):
        job = _run(client, selfcal_upload(network, lengths, 0.001, nominal=start, home=h))
        assert job["status"] == "succeeded", job
        results.append(client.get(f"/v1/jobs/{job['id']}/result").json()["result"])
    a, b = (np.array(r["parameters"]) for r in results)
    assert np.max(np.abs(a - b)) < 1e-6


def test_a_crash_after_storing_reruns_without_a_second_version(client, network, monkeypatch):
    from sqlalchemy import func, select

    from service.db.engine import unit_of_work
    from service.db.models import AuditEvent, CalibrationVersion, JobResult
    from service.usecases import jobs

    real = jobs.mark_succeeded

    def dies_once(db, claim):
        monkeypatch.setattr(jobs, "mark_succeeded", real)
        raise RuntimeError("worker lost between storing and finishing")

    monkeypatch.setattr(jobs, "mark_succeeded", dies_once)
    rng = np.random.default_rng(12)
    st, home, tg = selfcal_truth(rng, m=15)
    r = client.post("/v1/sessions", json=selfcal_upload(
        network, relative_lengths(st, home, tg, 0.001, rng), 0.001, nominal=st))
    job_id = r.json()["job"]["id"]
    assert execute_job(job_id, "w1") == "requeued"
    assert execute_job(job_id, "w2") == "succeeded"
    job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["status"] == "succeeded" and job["attempts"] == 2
    with unit_of_work() as db:
        count = {m.__name__: db.scalar(select(func.count()).select_from(m))
                 for m in (CalibrationVersion, JobResult)}
        actions = list(db.execute(select(AuditEvent.action)).scalars())
    assert count == {"CalibrationVersion": 1, "JobResult": 1}
    assert actions.count("version.created") == 1 and actions.count("job.succeeded") == 1
    assert render_report(job_id) == "ready"
    assert client.get(f"/v1/networks/{network}/versions/1/report.pdf").status_code == 200


def test_replay_and_audit_verify_commands(client, network, env):
    import os
    import subprocess
    import sys

    rng = np.random.default_rng(4)
    st, home, tg = selfcal_truth(rng, m=12)
    assert _run(client, selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng),
                                       0.001, nominal=st))["status"] == "succeeded"
    run_env = {**os.environ, **env}
    for args in (["replay", network], ["audit-verify", "--versions"]):
        r = subprocess.run([sys.executable, "-m", "service.cli", *args], env=run_env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, (args, r.stdout[-2000:], r.stderr[-2000:])
    r = subprocess.run([sys.executable, "-m", "service.cli", "replay", "no-such-network"],
                       env=run_env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1  # nothing to reproduce is not a success


def test_published_plan_example_runs(client, network):
    """The OpenAPI example of a plan upload is a session that plans successfully."""
    from service.api.examples import PLAN as PLAN_EXAMPLE

    job = _run(client, {**PLAN_EXAMPLE, "network_id": network})
    assert job["status"] == "succeeded", job
    res = client.get(f"/v1/jobs/{job['id']}/result").json()["result"]
    assert {r["name"] for r in res["comparison"]["rows"]} == {"as drawn", "B4 lower"}
