"""Reports off the job's critical path: a job is succeeded with its result, version and JSON
verdict; its HTML / PDF and its version's report are a work item of their own, visible as
``report: pending | ready | failed``, never a 500, never lost (a dead or failing renderer
leaves the item to the next)."""

from __future__ import annotations

import numpy as np

from service.usecases import reports
from service.usecases.jobs import execute_job
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _succeeded_job(client, network) -> dict:
    rng = np.random.default_rng(2)
    st, home, tg = selfcal_truth(rng, m=15)
    body = selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001,
                          nominal=st + rng.uniform(-50, 50, st.shape))
    job_id = client.post("/v1/sessions", json=body).json()["job"]["id"]
    assert execute_job(job_id, "test-worker") == "succeeded"
    return client.get(f"/v1/jobs/{job_id}").json()


def _stale_now(monkeypatch):
    from service.settings import get_settings

    monkeypatch.setenv("LVMCAL_STALE_AFTER_S", "0")
    get_settings.cache_clear()


def test_a_job_succeeds_before_its_documents_and_they_follow(client, network):
    job = _succeeded_job(client, network)
    jid, base = job["id"], f"/v1/networks/{network}/versions/1"
    assert job["report"] == "pending" and job["qa_verdict"] == "pass"
    # the verdict is there at once (JSON), the documents answer 409 + Retry-After
    rep = client.get(f"/v1/jobs/{jid}/report.json")
    assert rep.status_code == 200 and rep.json()["verdict"]["status"] == "pass"
    assert rep.json()["rendering"]["status"] == "pending" and rep.json()["figures"] == []
    for url in (f"/v1/jobs/{jid}/report.html", f"/v1/jobs/{jid}/report.pdf",
                base + "/report.json", base + "/report.pdf"):
        r = client.get(url)
        assert r.status_code == 409, (url, r.text)
        assert r.headers["Retry-After"] == "1"
        assert r.json()["type"].endswith("/report_pending")
    assert client.get(base).json()["report"] == "pending"
    assert reports.render_due_reports() == 1
    assert reports.render_due_reports() == 0  # nothing left, idempotent
    assert client.get(f"/v1/jobs/{jid}").json()["report"] == "ready"
    assert client.get(base).json()["report"] == "ready"
    full = client.get(f"/v1/jobs/{jid}/report.json").json()
    assert full["rendering"]["status"] == "ready" and full["figures"]
    # the documents carry the verdict stored with the job, unchanged
    assert full["verdict"] == rep.json()["verdict"] and full["checks"][0] == \
        {**rep.json()["checks"][0], "plots": full["checks"][0]["plots"]}
    html = client.get(f"/v1/jobs/{jid}/report.html")
    assert html.status_code == 200 and 'data-status="pass"' in html.text
    assert client.get(f"/v1/jobs/{jid}/report.pdf").content.startswith(b"%PDF")
    v = client.get(base + "/report.json")
    assert v.status_code == 200 and v.json()["verdict"]["status"] == "pass"


def test_a_renderer_that_dies_leaves_the_documents_to_the_next(client, network, monkeypatch):
    job = _succeeded_job(client, network)
    assert reports.claim_report(job["id"]) == 1  # claimed, then the renderer "dies"
    assert reports.render_report(job["id"]) == "skipped"  # a live claim is respected
    assert client.get(f"/v1/jobs/{job['id']}").json()["report"] == "pending"
    _stale_now(monkeypatch)  # its claim went silent
    assert reports.render_report(job["id"]) == "ready"
    assert client.get(f"/v1/jobs/{job['id']}/report.html").status_code == 200


def test_a_failed_rendering_is_visible_and_retried(client, network, monkeypatch):
    import service.reports.render as render

    job = _succeeded_job(client, network)

    def broken(*_a, **_k):
        raise RuntimeError("figure backend exploded")

    monkeypatch.setattr(render, "render_job_documents", broken)
    assert reports.render_report(job["id"]) == "failed"
    j = client.get(f"/v1/jobs/{job['id']}").json()
    assert j["report"] == "failed" and j["status"] == "succeeded" and j["qa_verdict"] == "pass"
    r = client.get(f"/v1/jobs/{job['id']}/report.pdf")
    assert r.status_code == 409 and r.json()["type"].endswith("/report_failed")
    assert "exploded" in r.json()["detail"] and int(r.headers["Retry-After"]) >= 1
    assert reports.render_due_reports() == 0  # not retried before stale_after_s
    monkeypatch.undo()
    _stale_now(monkeypatch)
    assert reports.render_due_reports() == 1
    assert client.get(f"/v1/jobs/{job['id']}").json()["report"] == "ready"
