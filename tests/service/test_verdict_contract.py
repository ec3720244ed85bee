"""One verdict per computation (issue 10): the job report and its version's report agree, a
non-PASS version needs a reviewer's written override to be approved / activated (audited,
printed on the report), reports show the record's current state, a calibration job names
the version it created, a failed job has a report, and ``lvmcal submit`` exits 1 on FAIL."""

from __future__ import annotations

import html as html_lib
import io
import re

import numpy as np
import pytest
from sqlalchemy import select, text

from service.db.engine import unit_of_work
from service.db.models import Artifact, AuditEvent, CalibrationVersion
from service.usecases.jobs import execute_job
from tests.service.test_registry_support import (
    NOMINAL_STATIONS,
    add_version,
    calibration_from,
    plausible_covariance,
)
from tests.support.jobs import run_upload
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload

AUDITOR = {"X-Actor": "audrey", "X-Roles": "auditor"}
REVIEWER = {"X-Actor": "rita", "X-Roles": "reviewer"}  # tolerances need a reviewer

RITA = {"X-Actor": "rita", "X-Roles": "reviewer"}
MEANING = "residuals and uncertainties reviewed; approved for production use"
OVERRIDE = ("station sigmas of 15 um are within the cell's 50 um budget; the tight "
            "network tolerance is a test setting")
BASE = "/v1/networks/{net}/versions/{n}"


def _session(net: str, seed: int = 21, m: int = 20) -> dict:
    rng = np.random.default_rng(seed)
    st, home, tg = selfcal_truth(rng, m=m)
    return selfcal_upload(net, relative_lengths(st, home, tg, 0.001, rng), 0.001,
                          nominal=st + rng.uniform(-200, 200, st.shape))


_run = run_upload


def _strict_network(client, net: str = "cell-strict") -> str:
    """A network whose tolerance on station sigmas no real calibration meets: FAIL."""
    r = client.post("/v1/networks", json={"id": net, "name": net, "kind": "multilateration",
                                          "tolerances": {"max_parameter_sigma": 1e-6}},
                    headers=REVIEWER)
    assert r.status_code == 201, r.text
    return net


def _pdf_text(content: bytes) -> str:
    from pypdf import PdfReader

    pdf = PdfReader(io.BytesIO(content))
    return re.sub(r"\s+", " ", " ".join(p.extract_text() for p in pdf.pages))


def _stored_state_at(version_id: str) -> set:
    with unit_of_work() as db:
        return set(db.scalars(select(Artifact.version_state_at).where(
            Artifact.calibration_version_id == version_id)))


def test_fail_candidate_override_approve_activate_walkthrough(client):
    net = _strict_network(client)
    job = _run(client, _session(net))
    assert job["status"] == "succeeded", job
    # the job names the version it created, and the one verdict
    assert job["qa_verdict"] == "fail"
    assert job["calibration_version_id"] is None  # a calibration uses no version
    cv = job["created_version"]
    assert cv["number"] == 1 and cv["qa_verdict"] == "fail"
    assert cv["href"] == f"/v1/networks/{net}/versions/1"
    assert job["links"]["created_version"] == cv["href"]
    res = client.get(f"/v1/jobs/{job['id']}/result").json()
    assert res["qa_verdict"] == "fail" and res["calibration_version"]["number"] == 1
    job_report = client.get(f"/v1/jobs/{job['id']}/report.json").json()
    assert job_report["verdict"]["status"] == "fail"
    assert "parameter_sigmas" in job_report["verdict"]["failed"]
    assert job_report["provenance"]["created_version"] == {"id": cv["id"], "number": 1}

    base = BASE.format(net=net, n=1)
    v = client.get(base).json()
    assert v["qa_verdict"] == "fail" and v["status"] == "candidate"
    assert v["qa"]["checks"] == job_report["checks"]
    assert v["qa"]["tolerances"] == job_report["tolerances"]
    # the version report: the job's checks and tolerances (+ drift, which only warns)
    vrep = client.get(base + "/report.json").json()
    assert vrep["verdict"]["status"] == job_report["verdict"]["status"] == "fail"
    assert vrep["verdict"]["failed"] == job_report["verdict"]["failed"]
    assert [c["id"] for c in vrep["checks"]] == [c["id"] for c in job_report["checks"]] + [
        "drift"]
    for a, b in zip(vrep["checks"], job_report["checks"], strict=False):
        assert (a["status"], a["value"], a["threshold"]) == (b["status"], b["value"],
                                                             b["threshold"])
    assert vrep["tolerances"]["max_parameter_sigma"] == 1e-6
    assert vrep["lifecycle"]["status"] == "candidate"
    assert vrep["lifecycle"]["approved_by"] is None

    # approving a FAIL needs an override with a written reason, by a reviewer
    r = client.post(base + "/approve", headers=RITA, json={"meaning": MEANING})
    assert r.status_code == 409, r.text
    p = r.json()
    assert p["type"].endswith("/verdict_not_pass") and "parameter_sigmas" in p["detail"]
    assert p["errors"][0] == {"field": "override", "reason": "verdict_not_pass",
                              "message": p["detail"]}
    r = client.post(base + "/approve", headers=RITA,
                    json={"meaning": MEANING, "override": {"reason": "   looks fine   "}})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "override.reason"
    r = client.post(base + "/approve", headers={"X-Actor": "sam", "X-Roles": "submitter"},
                    json={"meaning": MEANING, "override": {"reason": OVERRIDE}})
    assert r.status_code == 403 and r.json()["type"].endswith("/missing_role")
    assert client.get(base).json()["status"] == "candidate"
    r = client.post(base + "/approve", headers=RITA,
                    json={"meaning": MEANING, "override": {"reason": OVERRIDE}})
    assert r.status_code == 200, r.text
    assert r.json()["version"]["review_override"] == OVERRIDE
    # activation is a second decision: it needs its own override
    r = client.post(base + "/activate", headers=RITA, json={})
    assert r.status_code == 409 and r.json()["type"].endswith("/verdict_not_pass")
    r = client.post(base + "/activate", headers=RITA,
                    json={"reason": "first calibration of the cell",
                          "override": {"reason": OVERRIDE + " (activation)"}})
    assert r.status_code == 200, r.text
    v = client.get(base).json()
    assert (v["status"], v["reviewed_by"], v["review_meaning"], v["activated_by"]) == (
        "active", "rita", MEANING, "rita")
    assert v["activation_override"] == OVERRIDE + " (activation)"

    # the audit trail carries the verdict and both override reasons
    ev = client.get("/v1/audit/events", params={"subject_id": v["id"]},
                    headers=AUDITOR).json()["items"]
    assert [e["action"] for e in ev] == ["version.created", "version.approved",
                                         "version.activated"]
    assert ev[0]["details"]["qa_verdict"] == "fail"
    assert "parameter_sigmas" in ev[0]["details"]["failed_checks"]
    assert ev[1]["details"]["override"]["reason"] == OVERRIDE
    assert ev[1]["details"]["override"]["qa_verdict"] == "fail"
    assert ev[1]["details"]["meaning"] == MEANING
    assert ev[2]["details"]["override"]["reason"] == OVERRIDE + " (activation)"
    assert client.get("/v1/audit/verify", headers=AUDITOR).json()["valid"]
    rec = client.get(base + "/record.json").json()
    assert rec["approval"]["override"] == OVERRIDE and rec["version"]["qa_verdict"] == "fail"
    assert rec["activation"]["override"] == OVERRIDE + " (activation)"

    # the reports show the record's current state whenever fetched: JSON and HTML at once
    vrep = client.get(base + "/report.json").json()
    st = vrep["lifecycle"]
    assert (st["status"], st["approved_by"], st["meaning"], st["activated_by"]) == (
        "active", "rita", MEANING, "rita")
    assert st["approval_override"] == OVERRIDE and st["qa_verdict"] == "fail"
    assert st["state_sha256"] == v["state_sha256"]
    assert vrep["verdict"]["status"] == "fail"  # the verdict itself never changes
    html = client.get(base + "/report.html").text
    state = html[html.index('<section id="record-state"'):]
    state = html_lib.unescape(state[:state.index("</section>")])
    assert 'data-status="active"' in state and "rita" in state and MEANING in state
    assert OVERRIDE in state and "overridden by a reviewer" in state
    assert html.count('<section id="record-state"') == 1
    # ... and the PDF, rendered again for the new state once
    pdf = client.get(base + "/report.pdf")
    assert pdf.status_code == 200 and pdf.content.startswith(b"%PDF")
    flat = _pdf_text(pdf.content)
    assert "Status ACTIVE" in flat and "rita" in flat and MEANING in flat
    assert OVERRIDE[:40] in flat and "FAIL" in flat and "candidate" not in flat.lower()
    with unit_of_work() as db:
        changed_at = db.get(CalibrationVersion, v["id"]).status_changed_at
    assert _stored_state_at(v["id"]) == {changed_at}  # all three stored documents current
    again = client.get(base + "/report.pdf")
    assert again.content == pdf.content and again.headers["etag"] == pdf.headers["etag"]
    # replay recomputes the verdict with the recorded tolerances: FAIL again
    from service.usecases.replay import replay_network

    (row,) = replay_network(net)
    assert row["reproduced"] and row["verdict_reproduced"] is True, row
    assert "QA verdict FAIL reproduced" in row["message"]


def test_worker_refreshes_reports_after_a_transition(client, monkeypatch):
    from service.settings import get_settings
    from service.usecases import jobs

    monkeypatch.setenv("LVMCAL_REPORTS_PDF", "0")
    get_settings.cache_clear()
    r = client.post("/v1/networks", json={"id": "cell-ok", "name": "ok",
                                          "kind": "multilateration"})
    assert r.status_code == 201
    job = _run(client, _session("cell-ok", seed=5))
    assert job["status"] == "succeeded"
    verdict = job["qa_verdict"]
    assert job["created_version"]["qa_verdict"] == verdict
    base = BASE.format(net="cell-ok", n=1)
    body = {"meaning": MEANING}
    if verdict != "pass":  # whatever the default tolerances say, the gate is consistent
        body["override"] = {"reason": OVERRIDE}
    assert jobs.versions_needing_reports() == []  # rendered for its (candidate) state
    assert client.post(base + "/approve", headers=RITA, json=body).status_code == 200
    assert jobs.versions_needing_reports() == [job["created_version"]["id"]]
    assert jobs.backfill_version_reports() == 1
    assert jobs.versions_needing_reports() == [] and jobs.backfill_version_reports() == 0
    with unit_of_work() as db:
        art = db.execute(select(Artifact).where(
            Artifact.calibration_version_id == job["created_version"]["id"],
            Artifact.name == "report.html")).scalar_one()
        stored = art.content.decode()
    assert 'data-status="approved"' in stored and MEANING in stored
    assert client.get(base + "/report.html").text == stored  # current: served as stored


def test_pass_version_needs_no_override_and_refuses_one(client, network):
    cov = plausible_covariance(np.random.default_rng(7))
    n = add_version(network, calibration_from(NOMINAL_STATIONS, cov))
    base = BASE.format(net=network, n=n)
    assert client.get(base).json()["qa_verdict"] == "pass"
    r = client.post(base + "/approve", headers=RITA,
                    json={"meaning": MEANING, "override": {"reason": OVERRIDE}})
    assert r.status_code == 422 and r.json()["type"].endswith("/override_not_needed")
    r = client.post(base + "/approve", headers=RITA, json={"meaning": MEANING})
    assert r.status_code == 200 and r.json()["version"]["review_override"] is None
    assert client.post(base + "/activate", headers=RITA, json={}).status_code == 200


def test_version_without_a_recorded_verdict_needs_an_override(client, network):
    cov = plausible_covariance(np.random.default_rng(7))
    n = add_version(network, calibration_from(NOMINAL_STATIONS, cov), qa=None)
    base = BASE.format(net=network, n=n)
    assert client.get(base).json()["qa_verdict"] is None
    r = client.post(base + "/approve", headers=RITA, json={"meaning": MEANING})
    assert r.status_code == 409 and "not recorded" in r.json()["detail"]
    r = client.post(base + "/approve", headers=RITA,
                    json={"meaning": MEANING, "override": {"reason": OVERRIDE}})
    assert r.status_code == 200


def test_database_refuses_a_non_pass_approval_without_override_and_keeps_the_verdict(env):
    from tests.service.test_registry_support import make_network

    net = make_network()
    cov = plausible_covariance(np.random.default_rng(7))
    n = add_version(net, calibration_from(NOMINAL_STATIONS, cov), qa="fail")
    approve = text("UPDATE calibration_versions SET status = 'approved', reviewed_by = 'bob', "
                   "reviewed_at = CURRENT_TIMESTAMP, review_meaning = 'ok' WHERE number = :n")
    with pytest.raises(Exception, match="override"), unit_of_work() as db:
        db.execute(approve, {"n": n})
    for sql in ("UPDATE calibration_versions SET qa_verdict = 'pass'",
                "UPDATE calibration_versions SET qa = NULL"):
        with pytest.raises(Exception, match="immutable"), unit_of_work() as db:
            db.execute(text(sql))
    with unit_of_work() as db:  # with the override recorded in the same UPDATE it may move
        db.execute(text("UPDATE calibration_versions SET status = 'approved', "
                        "reviewed_by = 'bob', reviewed_at = CURRENT_TIMESTAMP, "
                        "review_meaning = 'ok', review_override = :o WHERE number = :n"),
                   {"n": n, "o": OVERRIDE})
    with pytest.raises(Exception, match="rewritten"), unit_of_work() as db:
        db.execute(text("UPDATE calibration_versions SET review_override = 'x'"))
    with pytest.raises(Exception, match="override"), unit_of_work() as db:
        db.execute(text("UPDATE calibration_versions SET status = 'active', "
                        "activated_by = 'bob' WHERE number = :n"), {"n": n})


def test_the_verdict_is_part_of_the_content_hash(env):
    from service.registry.versions import verify_content
    from tests.service.test_registry_support import make_network

    net = make_network()
    cov = plausible_covariance(np.random.default_rng(7))
    add_version(net, calibration_from(NOMINAL_STATIONS, cov), qa="fail")
    with unit_of_work() as db:
        v = db.execute(select(CalibrationVersion)).scalar_one()
        db.refresh(v, ["covariance"])
        assert verify_content(v) == []
        v.qa_verdict = "pass"  # in memory only: the hash no longer matches
        assert verify_content(v) == ["stored content does not match content_sha256"]
        db.expunge(v)


def test_failed_job_has_a_report_explaining_the_failure(client, network):
    rng = np.random.default_rng(3)
    flat = np.array([[0, 0, 0], [3000, 0, 0], [1500, 2598, 0], [1500, 866, 0.0]])
    st, home, tg = selfcal_truth(rng, m=20, stations=flat)
    job = _run(client, selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng),
                                      0.001, nominal=flat))
    assert job["status"] == "failed", job
    assert job["qa_verdict"] == "fail" and job["created_version"] is None
    reason = job["error"]["reason"]
    r = client.get(f"/v1/jobs/{job['id']}/report")
    assert r.status_code == 200, r.text
    rep = r.json()
    assert rep["report_type"] == "job" and rep["verdict"]["status"] == "fail"
    assert rep["verdict"]["failed"] == ["computation"]
    comp = rep["checks"][0]
    assert comp["id"] == "computation" and comp["value"] == reason
    assert job["error"]["message"] in comp["reason"]
    assert comp["details"]["reason"] == reason
    assert rep["provenance"]["job_id"] == job["id"]
    assert rep["provenance"]["session"]["id"] == job["session_id"]
    html = client.get(f"/v1/jobs/{job['id']}/report.html")
    assert html.status_code == 200 and reason in html.text and 'data-status="fail"' in html.text
    pdf = client.get(f"/v1/jobs/{job['id']}/report", headers={"Accept": "application/pdf"})
    assert pdf.status_code == 200 and pdf.content.startswith(b"%PDF")
    assert reason in _pdf_text(pdf.content).replace(" ", "") or "FAIL" in _pdf_text(pdf.content)
    assert client.get(f"/v1/jobs/{job['id']}/result").status_code == 409  # still no result


def test_time_limit_failure_report(client, network):
    from service.db.models import Job

    r = client.post("/v1/sessions", json=_session(network, m=12))
    jid = r.json()["job"]["id"]
    with unit_of_work() as db:
        job = db.get(Job, jid)
        job.status, job.attempts = "failed", 1
        job.error = {"reason": "time_limit", "message": "job exceeded its 600 s limit"}
    rep = client.get(f"/v1/jobs/{jid}/report.json").json()
    assert rep["checks"][0]["value"] == "time_limit"
    assert "did not finish within the job time limit" in rep["checks"][0]["reason"]


def _cli_client(client):
    """The test client as the CLI's httpx client, running queued jobs while it waits."""
    from sqlalchemy import select as sel

    from service.db.models import Job

    def pause(_s: float) -> None:
        with unit_of_work() as db:
            ids = list(db.scalars(sel(Job.id).where(Job.status == "queued")))
        for jid in ids:
            execute_job(jid, "cli-test")

    return pause


def test_cli_submit_prints_the_verdict_and_exits_1_on_fail(client, monkeypatch):
    import json

    from service.cli import submit
    from service.settings import get_settings

    monkeypatch.setenv("LVMCAL_REPORTS_PDF", "0")
    get_settings.cache_clear()
    net = _strict_network(client)
    out, err = io.StringIO(), io.StringIO()
    code = submit(client, json.dumps(_session(net, m=12)).encode(), pause=_cli_client(client),
                  out=out, err=err)
    assert code == 1
    summary = json.loads(out.getvalue())
    assert summary["qa_verdict"] == "fail"
    assert "verdict: FAIL" in err.getvalue()
    assert "failed parameter_sigmas:" in err.getvalue()
    assert "calibration version 1 created (candidate, QA FAIL)" in err.getvalue()
    assert "needs an override" in err.getvalue()
    # a failed job: non-zero, with the reason
    flat = np.array([[0, 0, 0], [3000, 0, 0], [1500, 2598, 0], [1500, 866, 0.0]])
    rng = np.random.default_rng(3)
    st, home, tg = selfcal_truth(rng, m=12, stations=flat)
    body = selfcal_upload(net, relative_lengths(st, home, tg, 0.001, rng), 0.001,
                          nominal=flat)
    out, err = io.StringIO(), io.StringIO()
    assert submit(client, json.dumps(body).encode(), pause=_cli_client(client), out=out,
                  err=err) == 1
    assert json.loads(out.getvalue())["status"] == "failed"
    assert "FAILED:" in err.getvalue() and "verdict: FAIL" in err.getvalue()


def test_cli_submit_exits_0_on_pass(client, monkeypatch):
    import json

    from service.cli import submit
    from service.settings import get_settings

    monkeypatch.setenv("LVMCAL_REPORTS_PDF", "0")
    get_settings.cache_clear()
    r = client.post("/v1/networks", json={"id": "cell-lax", "name": "lax",
                                          "kind": "multilateration",
                                          "tolerances": {"max_pdop": 100.0}},
                    headers=REVIEWER)
    assert r.status_code == 201
    out, err = io.StringIO(), io.StringIO()
    code = submit(client, json.dumps(_session("cell-lax", seed=5)).encode(),
                  pause=_cli_client(client), out=out, err=err)
    verdict = json.loads(out.getvalue())["qa_verdict"]
    assert (code, verdict) == (0, "pass"), err.getvalue()
    assert "verdict: PASS" in err.getvalue()
    assert "(candidate, QA PASS)" in err.getvalue()
    with unit_of_work() as db:
        ev = db.scalars(select(AuditEvent).where(AuditEvent.action == "job.succeeded")).all()
        assert ev[-1].details["summary"]["qa_verdict"] == "pass"
