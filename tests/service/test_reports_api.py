"""Report downloads: content negotiation, explicit suffixes, media types, filenames, problems."""

from __future__ import annotations

import hashlib
import json

import pytest

from service.api.routes.reports import negotiate

HTML = b"<!DOCTYPE html><html><body>report</body></html>"
PDF = b"%PDF-1.7 fake"
REPORT = {"schema_version": "1.0", "report_type": "job", "verdict": {"status": "pass"}}


def _store(job_status: str = "succeeded", *, html: bool = True, pdf: bool = True,
           report: dict | None = REPORT) -> str:
    from service.db.engine import unit_of_work
    from service.db.models import Artifact, Job, JobResult, MeasurementSession, Network

    with unit_of_work() as db:
        if db.get(Network, "cell-r") is None:
            db.add(Network(id="cell-r", name="R", kind="multilateration", instruments=[],
                           tolerances={}, created_by="t"))
            db.flush()
        s = MeasurementSession(network_id="cell-r", kind="multilateration.selfcal", raw=b"{}",
                               content_type="application/json", sha256="0" * 64,
                               size_bytes=2, uploaded_by="t")
        db.add(s)
        db.flush()
        job = Job(network_id="cell-r", session_id=s.id, kind="multilateration.selfcal",
                  status=job_status, created_by="t")
        db.add(job)
        db.flush()
        if job_status == "succeeded":
            db.add(JobResult(job_id=job.id, summary={}, payload={}, report=report))
            for name, mt, content, want in (("report.html", "text/html", HTML, html),
                                            ("report.pdf", "application/pdf", PDF, pdf)):
                if want:
                    db.add(Artifact(job_id=job.id, name=name, media_type=mt, content=content,
                                    sha256=hashlib.sha256(content).hexdigest()))
        return job.id


def _version(with_reports: bool = True) -> None:
    from service.db.engine import unit_of_work
    from service.db.models import Artifact, CalibrationVersion, Network

    with unit_of_work() as db:
        if db.get(Network, "cell-r") is None:
            db.add(Network(id="cell-r", name="R", kind="multilateration", instruments=[],
                           tolerances={}, created_by="t"))
            db.flush()
        n = 1 if with_reports else 2
        v = CalibrationVersion(network_id="cell-r", number=n, kind="multilateration.selfcal",
                               parameters={}, parameter_names=[], datum={}, covariance=b"",
                               covariance_shape=[0, 0], covariance_sha256="0" * 64,
                               inputs=[], solver={}, content_sha256="1" * 64, created_by="t")
        db.add(v)
        db.flush()
        if with_reports:
            for name, mt, content in (("report.json", "application/json",
                                       json.dumps(REPORT).encode()),
                                      ("report.html", "text/html", HTML),
                                      ("report.pdf", "application/pdf", PDF)):
                db.add(Artifact(calibration_version_id=v.id, name=name, media_type=mt,
                                content=content, sha256=hashlib.sha256(content).hexdigest()))


@pytest.mark.parametrize(("accept", "fmt"), [
    (None, "json"), ("*/*", "json"), ("application/json", "json"), ("text/html", "html"),
    ("application/pdf", "pdf"), ("text/html;q=0.4, application/pdf;q=0.9", "pdf"),
    ("text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8", "html"),
    ("application/json;q=0, */*", "html"), ("image/png", None)])
def test_negotiate(accept, fmt):
    assert negotiate(accept) == fmt


def test_job_report_negotiation_and_suffixes(client):
    jid = _store()
    r = client.get(f"/v1/jobs/{jid}/report")
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert r.json() == REPORT
    assert r.headers["vary"] == "Accept"
    r = client.get(f"/v1/jobs/{jid}/report", headers={"Accept": "text/html"})
    assert r.status_code == 200 and r.content == HTML
    assert r.headers["content-type"].startswith("text/html")
    assert r.headers["content-disposition"] == \
        f'inline; filename="lvmcal-job-{jid}-report.html"'
    r = client.get(f"/v1/jobs/{jid}/report", headers={"Accept": "application/pdf"})
    assert r.content == PDF and r.headers["content-type"] == "application/pdf"
    assert r.headers["content-disposition"] == \
        f'attachment; filename="lvmcal-job-{jid}-report.pdf"'
    assert r.headers["etag"] == f'"{hashlib.sha256(PDF).hexdigest()}"'
    for fmt, body in (("json", json.dumps(REPORT).encode()), ("html", HTML), ("pdf", PDF)):
        r = client.get(f"/v1/jobs/{jid}/report.{fmt}", headers={"Accept": "image/png"})
        assert r.status_code == 200 and json.loads(r.content) == REPORT if fmt == "json" \
            else r.content == body
    r = client.get(f"/v1/jobs/{jid}/report", headers={"Accept": "image/png"})
    assert r.status_code == 406
    assert r.headers["content-type"] == "application/problem+json"
    assert client.get(f"/v1/jobs/{jid}/report.xml").status_code == 422


def test_job_report_problems(client):
    r = client.get("/v1/jobs/nope/report")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    queued = _store("queued")
    r = client.get(f"/v1/jobs/{queued}/report.html")
    assert r.status_code == 409 and r.json()["type"].endswith("not_finished")
    no_pdf = _store(pdf=False, report=None)
    r = client.get(f"/v1/jobs/{no_pdf}/report.pdf")
    assert r.status_code == 404 and "PDF" in r.json()["detail"]
    assert r.json()["type"].endswith("report_not_found")
    assert client.get(f"/v1/jobs/{no_pdf}/report").status_code == 404  # no JSON report
    assert client.get(f"/v1/jobs/{no_pdf}/report.html").status_code == 200


@pytest.fixture
def reports_client(env):
    """An app with only the reports router (the registry's versions router also serves
    ``.../report.{fmt}``; these tests pin this module's behaviour on its own)."""
    from fastapi import APIRouter, FastAPI
    from fastapi.testclient import TestClient

    from service.api import problems
    from service.api.routes import reports

    app = FastAPI()
    problems.install(app)
    v1 = APIRouter(prefix="/v1")
    v1.include_router(reports.router)
    app.include_router(v1)
    with TestClient(app) as c:
        yield c


def test_version_report_downloads(reports_client):
    client = reports_client
    _version(with_reports=True)
    _version(with_reports=False)
    r = client.get("/v1/networks/cell-r/versions/1/report")
    assert r.status_code == 200 and r.json() == REPORT
    r = client.get("/v1/networks/cell-r/versions/1/report", headers={"Accept": "text/html"})
    assert r.content == HTML
    assert r.headers["content-disposition"] == 'inline; filename="lvmcal-cell-r-v1-report.html"'
    r = client.get("/v1/networks/cell-r/versions/1/report.pdf")
    assert r.content == PDF and r.headers["content-type"] == "application/pdf"
    r = client.get("/v1/networks/cell-r/versions/2/report.pdf")
    assert r.status_code == 404 and "none was rendered" in r.json()["detail"]
    r = client.get("/v1/networks/cell-r/versions/9/report")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"


def test_report_schema_published(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    assert "/v1/jobs/{job_id}/report" in paths
    assert "/v1/networks/{network_id}/versions/{number}/report.{fmt}" in paths
    assert "Report" in spec["components"]["schemas"]
    ok = paths["/v1/jobs/{job_id}/report"]["get"]["responses"]["200"]["content"]
    assert set(ok) == {"application/json", "text/html", "application/pdf"}
