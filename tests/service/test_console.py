"""The web console over HTTP (no browser): sessions, cookies, CSRF, roles, sites, pages.

The browser walk-through is tests/e2e/test_console_browser.py; this checks the rules one by
one, on SQLite and (in .ci/run) PostgreSQL.
"""

from __future__ import annotations

import re
from datetime import timedelta

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, text, update

from service.db.engine import get_engine, unit_of_work
from service.db.models import ConsoleSession, utcnow
from service.keys import revoke_key
from service.settings import get_settings
from service.usecases.jobs import execute_job
from service.usecases.reports import render_report
from tests.support.console_site import create_people, populate
from tests.support.sessions import selfcal_upload

BASE = "https://testserver"
SAME_ORIGIN = {"Origin": BASE}


@pytest.fixture
def site(env, monkeypatch):
    """tests/support/console_site.py's people, networks and finished self-calibrations
    (cell-a v1, v2 by Sam, v3 by Rob, all pass; cell-f v1 fails; cell-b at plant-b).
    Reports are rendered only where a test asks (``render_report``: 1-2 s each)."""
    from service.api.app import create_app

    monkeypatch.setenv("LVMCAL_REPORTS_PDF", "0")
    get_settings.cache_clear()

    keys = create_people()
    app = create_app()
    api = TestClient(app, base_url=BASE)
    for _who, job in populate(api, keys):
        assert execute_job(job, "test-worker") == "succeeded"
    with api:
        yield app, keys


def browser(app) -> TestClient:
    """A fresh client with its own cookie jar (one per person)."""
    return TestClient(app, base_url=BASE, follow_redirects=False)


def sign_in(app, key: str, next_: str = "/console/") -> tuple[TestClient, str]:
    """A client signed in with ``key``; returns it and the CSRF token of its forms."""
    c = browser(app)
    form = c.get("/console/sign-in")
    token = re.search(r'name="csrf" value="([^"]+)"', form.text).group(1)
    r = c.post("/console/sign-in", data={"api_key": key, "csrf": token, "next": next_},
               headers=SAME_ORIGIN)
    assert r.status_code == 303, r.text
    page = c.get("/console/networks")
    assert page.status_code == 200, page.text
    return c, re.search(r'<meta name="csrf-token" content="([^"]+)"', page.text).group(1)


def state_of(c: TestClient, path: str) -> str:
    return re.search(r'id="state-hash">([0-9a-f]{64})<', c.get(path).text).group(1)


# ------------------------------------------------------------------- sessions, cookies
def test_pages_need_a_session_and_say_where_to_sign_in(site):
    app, _ = site
    c = browser(app)
    for path in ("/console/", "/console/networks/cell-a", "/console/jobs", "/console/audit",
                 "/console/networks/cell-a/versions/1/report.html"):
        r = c.get(path)
        assert r.status_code == 303, path
        assert r.headers["location"].startswith("/console/sign-in?next=%2Fconsole"), path
    assert c.get("/console").status_code == 308


def test_the_cookie_is_httponly_secure_strict_and_the_token_is_hashed_at_rest(site):
    app, keys = site
    c = browser(app)
    token = re.search(r'name="csrf" value="([^"]+)"', c.get("/console/sign-in").text).group(1)
    r = c.post("/console/sign-in", data={"api_key": keys["Rita"], "csrf": token},
               headers=SAME_ORIGIN)
    cookie = next(v for v in r.headers.get_list("set-cookie")
                  if v.startswith("lvmcal_console="))
    attrs = {a.strip().split("=")[0].lower() for a in cookie.split(";")[1:]}
    assert {"httponly", "secure", "path", "samesite", "max-age"} <= attrs
    assert "samesite=lax" in cookie.lower() and "path=/console" in cookie.lower()
    value = cookie.split(";")[0].split("=", 1)[1]
    assert len(value) >= 40
    with get_engine().connect() as conn:  # no column of any table holds the token
        for table in ("console_sessions", "api_keys", "audit_events"):
            for row in conn.execute(text(f"SELECT * FROM {table}")):
                assert value not in repr(tuple(row)), table


def test_a_wrong_key_is_refused_on_the_page(site):
    app, keys = site
    c = browser(app)
    token = re.search(r'name="csrf" value="([^"]+)"', c.get("/console/sign-in").text).group(1)
    r = c.post("/console/sign-in", data={"api_key": keys["Rita"][:-2] + "xx", "csrf": token},
               headers=SAME_ORIGIN)
    assert r.status_code == 401 and "unknown API key" in r.text
    assert "lvmcal_console=" not in r.headers.get("set-cookie", "")


def test_sign_in_needs_its_own_csrf_token(site):
    app, keys = site
    c = browser(app)
    c.get("/console/sign-in")
    r = c.post("/console/sign-in", data={"api_key": keys["Rita"], "csrf": "forged"},
               headers=SAME_ORIGIN)
    assert r.status_code == 403 and "csrf" in r.text
    fresh = browser(app)  # a token without its cookie (another browser's) is refused too
    r = fresh.post("/console/sign-in", data={"api_key": keys["Rita"], "csrf": "x" * 32})
    assert r.status_code == 403


def test_next_never_leaves_the_console(site):
    app, keys = site
    for target in ("https://evil.example/", "//evil.example/console", "/v1/keys",
                   "/console//evil.example"):
        c = browser(app)
        token = re.search(r'name="csrf" value="([^"]+)"',
                          c.get("/console/sign-in").text).group(1)
        r = c.post("/console/sign-in", data={"api_key": keys["Rita"], "csrf": token,
                                              "next": target}, headers=SAME_ORIGIN)
        assert r.headers["location"] == "/console/", target


def test_sign_out_ends_the_session_on_the_server(site):
    app, keys = site
    c, csrf = sign_in(app, keys["Rita"])
    old = c.cookies.get("lvmcal_console")
    assert c.post("/console/sign-out", data={"csrf": csrf}, headers=SAME_ORIGIN
                  ).status_code == 303
    r = browser(app).get("/console/networks", headers={"Cookie": f"lvmcal_console={old}"})
    assert r.status_code == 303 and "why=ended" in r.headers["location"]


def test_revoking_the_key_ends_its_sessions_at_once(site):
    app, keys = site
    c, _ = sign_in(app, keys["Rita"])
    with unit_of_work() as db:
        key_id = keys["Rita"].split("_")[1]
        revoke_key(db, key_id, site="plant-a", by="admin")
    r = c.get("/console/networks")
    assert r.status_code == 303 and "why=revoked" in r.headers["location"]


def test_idle_and_expired_sessions_end(site, monkeypatch):
    app, keys = site
    c, _ = sign_in(app, keys["Rita"])
    with unit_of_work() as db:
        db.execute(update(ConsoleSession).values(last_seen_at=utcnow() - timedelta(hours=2)))
    assert "why=expired" in c.get("/console/networks").headers["location"]
    c, _ = sign_in(app, keys["Rita"])
    with unit_of_work() as db:
        db.execute(update(ConsoleSession).values(expires_at=utcnow() - timedelta(seconds=1)))
    assert "why=expired" in c.get("/console/networks").headers["location"]


def test_open_mode_says_a_key_is_needed(env):
    from service.api.app import create_app

    with TestClient(create_app(), base_url=BASE) as c:
        page = c.get("/console/sign-in")
        assert page.status_code == 200 and "no API keys yet" in page.text
        assert c.get("/console/networks", follow_redirects=False).status_code == 303


# --------------------------------------------------------------------------------- CSRF
def test_every_changing_form_needs_the_session_csrf_token(site):
    app, keys = site
    c, csrf = sign_in(app, keys["Rita"])
    state = state_of(c, "/console/networks/cell-a/versions/1")
    approve = "/console/networks/cell-a/versions/1/approve"
    body = {"meaning": "reviewed residuals", "state": state}
    for data, headers in (({**body}, SAME_ORIGIN),                       # no token
                          ({**body, "csrf": "0" * 64}, SAME_ORIGIN),     # a wrong token
                          ({**body, "csrf": csrf}, {"Origin": "https://evil.example"}),
                          ({**body, "csrf": csrf}, {"Sec-Fetch-Site": "cross-site"})):
        r = c.post(approve, data=data, headers=headers)
        assert r.status_code == 403 and 'data-reason="csrf"' in r.text, (data, headers)
    other, _ = sign_in(app, keys["Rob"])  # another session's token is not this one's
    r = other.post(approve, data={**body, "csrf": csrf}, headers=SAME_ORIGIN)
    assert r.status_code == 403 and 'data-reason="csrf"' in r.text
    for path in ("/console/audit/verify", "/console/sign-out"):
        assert c.post(path, data={}, headers=SAME_ORIGIN).status_code == 403, path
    with unit_of_work() as db:  # nothing moved
        from service.db.models import CalibrationVersion

        assert db.execute(select(CalibrationVersion.status).where(
            CalibrationVersion.network_id == "cell-a", CalibrationVersion.number == 1)
        ).scalar_one() == "candidate"
    r = c.post(approve, data={**body, "csrf": csrf}, headers=SAME_ORIGIN)
    assert r.status_code == 303 and r.headers["location"].endswith("?done=approve")


# ------------------------------------------------------------------------ the life cycle
def test_review_rules_are_the_apis(site):
    app, keys = site
    sam, sam_csrf = sign_in(app, keys["Sam"])
    page = sam.get("/console/networks/cell-a/versions/1").text
    assert 'id="review-refused"' in page and 'id="approve-form"' not in page
    state = state_of(sam, "/console/networks/cell-a/versions/1")
    r = sam.post("/console/networks/cell-a/versions/1/approve", headers=SAME_ORIGIN,
                 data={"csrf": sam_csrf, "state": state, "meaning": "fine by me"})
    assert r.status_code == 403 and 'data-reason="missing_role"' in r.text

    rob, rob_csrf = sign_in(app, keys["Rob"])  # Rob created version 3
    page = rob.get("/console/networks/cell-a/versions/3").text
    assert 'id="own-version"' in page and 'id="approve-form"' not in page
    r = rob.post("/console/networks/cell-a/versions/3/approve", headers=SAME_ORIGIN,
                 data={"csrf": rob_csrf, "meaning": "my own work",
                       "state": state_of(rob, "/console/networks/cell-a/versions/3")})
    assert r.status_code == 403 and 'data-reason="self_approval"' in r.text

    rita, csrf = sign_in(app, keys["Rita"])
    f1 = "/console/networks/cell-f/versions/1"
    assert 'id="override-needed"' in rita.get(f1).text
    r = rita.post(f1 + "/approve", headers=SAME_ORIGIN,
                  data={"csrf": csrf, "meaning": "reviewed", "state": state_of(rita, f1)})
    assert r.status_code == 409 and 'data-reason="verdict_not_pass"' in r.text
    r = rita.post(f1 + "/approve", headers=SAME_ORIGIN, data={
        "csrf": csrf, "meaning": "reviewed", "override": "too short",
        "state": state_of(rita, f1)})
    assert r.status_code == 422 and "override" in r.text
    r = rita.post(f1 + "/approve", headers=SAME_ORIGIN, data={
        "csrf": csrf, "meaning": "reviewed", "state": state_of(rita, f1),
        "override": "the 1 nm tolerance is a typing error; 45 um is fit for this fixture"})
    assert r.status_code == 303
    assert "typing error" in rita.get(f1).text

    v1 = "/console/networks/cell-a/versions/1"
    r = rita.post(v1 + "/approve", headers=SAME_ORIGIN,
                  data={"csrf": csrf, "meaning": "reviewed", "state": "f" * 64})
    assert r.status_code == 412 and 'data-reason="stale_state"' in r.text
    for action, extra in (("approve", {"meaning": "reviewed, approved"}),
                          ("activate", {"reason": "first"})):
        r = rita.post(f"{v1}/{action}", headers=SAME_ORIGIN,
                      data={"csrf": csrf, "state": state_of(rita, v1), **extra})
        assert r.status_code == 303, r.text
    api = browser(app)
    got = api.get("/v1/networks/cell-a/versions/active",
                  headers={"Authorization": f"Bearer {keys['Sam']}"}).json()
    assert (got["number"], got["reviewed_by"], got["review_meaning"], got["activated_by"]) \
        == (1, "rita", "reviewed, approved", "rita")
    events = api.get("/v1/audit/events?subject_id=" + got["id"],
                     headers={"Authorization": f"Bearer {keys['Rita']}"}).json()["items"]
    assert [e["action"] for e in events][-2:] == ["version.approved", "version.activated"]
    r = rita.post(f"{v1}/activate", headers=SAME_ORIGIN,
                  data={"csrf": csrf, "state": state_of(rita, v1)})
    assert r.status_code == 409  # already active: an illegal transition, named


# ------------------------------------------------------------------------ roles and sites
def test_a_site_sees_nothing_of_another(site):
    app, keys = site
    bea, _ = sign_in(app, keys["Bea"])
    listing = bea.get("/console/networks").text
    assert 'data-network="cell-b"' in listing and "cell-a" not in listing
    for path in ("/console/networks/cell-a", "/console/networks/cell-a/versions/1",
                 "/console/networks/cell-a/versions/1/report.html",
                 "/console/networks/cell-a/versions/1/record.json",
                 "/console/networks/cell-a/versions/2?compare=1"):
        r = bea.get(path)
        assert r.status_code == 404 and "cell-a" not in r.text.split("</header>")[0], path
    for path in ("/console/jobs", "/console/audit"):
        assert "cell-a" not in bea.get(path).text.split("<main")[1], path
    assert 'id="no-jobs"' in bea.get("/console/jobs?network_id=cell-a").text
    assert 'id="no-events"' in bea.get("/console/audit?network_id=cell-a").text
    rita, _ = sign_in(app, keys["Rita"])
    jobs_a = rita.get("/console/jobs").text
    job_ids = re.findall(r'data-job="([0-9a-f]+)"', jobs_a)
    assert len(job_ids) == 4
    assert bea.get(f"/console/jobs/{job_ids[0]}/report.html").status_code == 404


def test_the_audit_pages_need_the_audit_permission(site):
    app, keys = site
    sam, csrf = sign_in(app, keys["Sam"])
    assert sam.get("/console/audit").status_code == 403
    assert sam.post("/console/audit/verify", data={"csrf": csrf}, headers=SAME_ORIGIN
                    ).status_code == 403
    assert 'href="/console/audit"' not in sam.get("/console/networks").text
    ann, csrf = sign_in(app, keys["Ann"])  # an auditor: reads and verifies, never reviews
    r = ann.post("/console/audit/verify", data={"csrf": csrf, "versions": "true"},
                 headers=SAME_ORIGIN)
    assert r.status_code == 200 and 'data-valid="true"' in r.text, r.text.split("<main")[1][:1500]
    assert "versions re-hashed" in r.text
    assert 'id="approve-form"' not in ann.get("/console/networks/cell-a/versions/1").text


# -------------------------------------------------------------------------------- pages
def test_pages_show_units_offsets_and_words_for_verdicts(site):
    app, keys = site
    c, _ = sign_in(app, keys["Rita"])
    for path in ("/console/networks", "/console/networks/cell-a",
                 "/console/networks/cell-a/versions/2?compare=1", "/console/jobs",
                 "/console/audit"):
        page = c.get(path)
        assert page.status_code == 200, path
        assert "+00:00</time>" in page.text, path  # every time with its offset
        assert "mm" in page.text, path
        assert page.headers["cache-control"] == "no-store"
        assert "script-src 'none'" in page.headers["content-security-policy"]
        assert "<script" not in page.text
    networks = c.get("/console/networks").text
    assert "✓</span> PASS" in networks and "✗</span> FAIL" in networks  # not colour alone
    history = c.get("/console/networks/cell-a").text
    assert 'id="drift-plot"' in history and "<svg" in history and "u(|Δ|) (mm)" in history
    assert history.count("<tr") >= 1 + 6  # header + 3 stations x 2 pairs
    diff = c.get("/console/networks/cell-a/versions/2?compare=1").text
    assert "From v1 to v2" in diff


def test_the_report_and_record_are_the_apis_bytes(site):
    app, keys = site
    c, _ = sign_in(app, keys["Rita"])
    jobs = re.findall(r'data-job="([0-9a-f]+)"', c.get("/console/jobs?network_id=cell-a").text)
    page = c.get("/console/networks/cell-a/versions/3").text
    assert "being rendered" in page and 'iframe id="report"' not in page
    render_report(jobs[0])  # newest first: the job of version 3
    assert 'iframe id="report"' in c.get("/console/networks/cell-a/versions/3").text
    api = browser(app)
    h = {"Authorization": f"Bearer {keys['Rita']}"}
    for doc in ("report.html", "record.json"):
        mine = c.get(f"/console/networks/cell-a/versions/3/{doc}")
        theirs = api.get(f"/v1/networks/cell-a/versions/3/{doc}", headers=h)
        assert mine.status_code == theirs.status_code == 200
        if doc == "report.html":
            assert mine.content == theirs.content
        else:  # the same record, exported at another second
            assert mine.json()["record_sha256"] == theirs.json()["record_sha256"]
    assert c.get(f"/console/jobs/{jobs[0]}/report.html").content == api.get(
        f"/v1/jobs/{jobs[0]}/report.html", headers=h).content
    pending = c.get(f"/console/jobs/{jobs[1]}/report.html")  # not rendered: said so
    assert pending.status_code == 409 and "not available" in pending.text
    assert pending.headers["refresh"] == "1"


def test_lists_page_with_the_apis_cursors(site):
    app, keys = site
    api = browser(app)
    h = {"Authorization": f"Bearer {keys['Rita']}"}
    for i in range(50):
        assert api.post("/v1/networks", json={"id": f"line-{i:02d}", "name": "L",
                                              "kind": "wmps"}, headers=h).status_code == 201
    c, _ = sign_in(app, keys["Rita"])
    first = c.get("/console/networks").text
    assert first.count('data-network="') == 50
    nxt = re.search(r'href="([^"]+)" rel="next"', first).group(1).replace("&amp;", "&")
    second = c.get(nxt).text
    seen = set(re.findall(r'data-network="([^"]+)"', first)) | set(
        re.findall(r'data-network="([^"]+)"', second))
    assert len(seen) == 52 and 'rel="first"' in second and 'rel="next"' not in second
    only_wmps = c.get("/console/networks?kind=wmps").text
    assert only_wmps.count('data-network="') == 50
    r = c.get("/console/jobs?cursor=not-a-cursor")
    assert r.status_code == 422 and "cursor" in r.text
    r = c.get("/console/jobs?status=exploded")
    assert r.status_code == 422
    filtered = c.get("/console/jobs?network_id=cell-f&status=succeeded").text
    assert filtered.count('data-job="') == 1
    events = c.get("/console/audit?actor=rob").text
    assert set(re.findall(r'data-actor="([^"]+)"', events)) == {"rob"}


def test_sign_in_warns_when_the_secure_cookie_would_be_dropped(site):
    app, _ = site
    for base, warned in (("http://plant-server.example", True), ("https://plant-server", False),
                         ("http://127.0.0.1:8000", False), ("http://localhost", False)):
        page = TestClient(app, base_url=base).get("/console/sign-in").text
        assert ('id="insecure"' in page) is warned, base
    behind_tls = TestClient(app, base_url="http://plant-server.example").get(
        "/console/sign-in", headers={"X-Forwarded-Proto": "https"}).text
    assert 'id="insecure"' not in behind_tls


def test_a_failed_job_is_listed_with_its_reason(site):
    app, keys = site
    api = browser(app)
    r = api.post("/v1/sessions", json=selfcal_upload("cell-a", np.zeros((10, 4)), 0.001),
                 headers={"Authorization": f"Bearer {keys['Sam']}"})
    job = r.json()["job"]["id"]
    assert execute_job(job, "test-worker") == "failed"
    c, _ = sign_in(app, keys["Rita"])
    page = c.get("/console/jobs?status=failed")
    assert page.status_code == 200
    row = re.search(rf'<tr data-job="{job}" data-status="failed">.*?</tr>', page.text, re.S)
    assert row and "no_convergence" in row.group(0) and "FAIL" in row.group(0)
    assert "data.stations[].nominal" in row.group(0)  # the field the reason names
    report = c.get(f"/console/jobs/{job}/report.html")  # built from the job's error
    assert report.status_code == 200 and "no_convergence" in report.text


def test_a_form_posted_after_the_session_ended_returns_to_its_page(site):
    app, keys = site
    c, csrf = sign_in(app, keys["Rita"])
    state = state_of(c, "/console/networks/cell-a/versions/1")
    with unit_of_work() as db:
        db.execute(update(ConsoleSession).values(expires_at=utcnow() - timedelta(seconds=1)))
    r = c.post("/console/networks/cell-a/versions/1/approve", headers=SAME_ORIGIN,
               data={"csrf": csrf, "state": state, "meaning": "reviewed"})
    assert r.status_code == 303
    assert "next=%2Fconsole%2Fnetworks%2Fcell-a%2Fversions%2F1&" in r.headers["location"]
    r = c.get("/console/networks/cell-a/versions/2?compare=1")
    assert "next=%2Fconsole%2Fnetworks%2Fcell-a%2Fversions%2F2%3Fcompare%3D1" in \
        r.headers["location"]


def test_origins_behind_a_proxy(site, monkeypatch):
    app, keys = site
    c, csrf = sign_in(app, keys["Rita"])
    verify = {"csrf": csrf}
    proxied = {"Origin": "https://metrology.plant.example",
               "X-Forwarded-Host": "metrology.plant.example"}
    assert c.post("/console/audit/verify", data=verify, headers=proxied).status_code == 200
    public = {"Origin": "https://metrology.plant.example"}
    assert c.post("/console/audit/verify", data=verify, headers=public).status_code == 403
    monkeypatch.setenv("LVMCAL_CONSOLE_ORIGINS", '["https://metrology.plant.example"]')
    get_settings.cache_clear()
    assert c.post("/console/audit/verify", data=verify, headers=public).status_code == 200


def test_reports_shown_by_the_console_are_sandboxed(site):
    app, keys = site
    c, _ = sign_in(app, keys["Rita"])
    job = re.findall(r'data-job="([0-9a-f]+)"', c.get("/console/jobs?network_id=cell-a").text)[0]
    render_report(job)
    r = c.get("/console/networks/cell-a/versions/3/report.html")
    assert r.status_code == 200
    csp = r.headers["content-security-policy"]
    assert csp.startswith("sandbox") and "default-src 'none'" in csp and "script" not in csp


def test_drift_between_consecutive_versions_leaves_rejected_ones_out(site):
    app, keys = site
    rita, csrf = sign_in(app, keys["Rita"])
    before = rita.get("/console/networks/cell-a").text
    assert "v1 → v2" in before and "v2 → v3" in before
    r = rita.post("/console/networks/cell-a/versions/2/reject", headers=SAME_ORIGIN, data={
        "csrf": csrf, "reason": "wrong targets", "state": state_of(
            rita, "/console/networks/cell-a/versions/2")})
    assert r.status_code == 303
    after = rita.get("/console/networks/cell-a").text
    assert "v1 → v3" in after and "v1 → v2" not in after and "v2 → v3" not in after
    ratio = re.findall(r"<td>([0-9.e+-]+) \((\d); ([0-9.]+|∞)\)</td>\s*<td>([0-9.e+-]+)</td>",
                       after)
    assert len(ratio) == 3 and {k for _, k, _, _ in ratio} <= {"1", "2", "3"}
    assert all(nu != "∞" for _, _, nu, _ in ratio)  # s0^2-scaled: a finite dof


def test_consecutive_drift_is_the_pairwise_diffs_of_the_api(site):
    """GET .../drift/consecutive (what the console plots) agrees with the diff of each pair
    of consecutive versions, station by station."""
    app, keys = site
    api = browser(app)
    h = {"Authorization": f"Bearer {keys['Sam']}"}
    drift = api.get("/v1/networks/cell-a/drift/consecutive", headers=h).json()
    assert [(p["from"], p["to"]) for p in drift["pairs"]] == [(1, 2), (2, 3)]
    for st in drift["stations"]:
        for step in st["steps"]:
            diff = api.get(f"/v1/networks/cell-a/versions/diff?from={step['from']}"
                           f"&to={step['to']}", headers=h).json()
            same = next(s for s in diff["stations"] if s["station"] == st["station"])
            for key in ("mahalanobis", "dof", "dof_variance", "critical_value", "p_value",
                        "significant", "distance"):
                assert step[key] == same[key], (st["station"], step, key)
    assert api.get("/v1/networks/cell-a/drift/consecutive?last=1", headers=h
                   ).status_code == 422
    other = {"Authorization": f"Bearer {keys['Bea']}"}
    assert api.get("/v1/networks/cell-a/drift/consecutive", headers=other).status_code == 404


def test_a_wmps_network_renders_with_rotations_in_rad(site):
    """Transmitter poses: rotations (rad) and translations (mm) in the diff; the drift of
    the head positions between the two orientations; no template assumes stations xyz."""
    from tests.support.wmps_sessions import orientation_upload

    app, keys = site
    api = browser(app)
    h = {"Authorization": f"Bearer {keys['Rob']}"}
    assert api.post("/v1/networks", json={"id": "hall-w", "name": "W", "kind": "wmps"},
                    headers=h).status_code == 201
    for seed in (1, 2):
        _, body = orientation_upload("hall-w", seed=seed)
        r = api.post("/v1/sessions", json=body, headers=h)
        assert r.status_code == 202, r.text
        assert execute_job(r.json()["job"]["id"], "test-worker") == "succeeded"
    c, _ = sign_in(app, keys["Rita"])
    history = c.get("/console/networks/hall-w")
    assert history.status_code == 200 and "wmps.orientation" in history.text
    assert 'id="drift-table"' in history.text and "v1 → v2" in history.text
    diff = c.get("/console/networks/hall-w/versions/2?compare=1")
    assert diff.status_code == 200
    assert "rot_x, rot_y, rot_z, T_x, T_y, T_z" in diff.text and "rotations in rad" in diff.text
    assert re.search(r"<th scope=\"row\">T1\.rot_x</th>", diff.text)


def test_the_timeline_is_newest_first_and_pages_like_the_api(site):
    app, keys = site
    api = browser(app)
    h = {"Authorization": f"Bearer {keys['Sam']}"}
    desc = api.get("/v1/networks/cell-a/versions?order=desc&limit=2", headers=h).json()
    assert [v["number"] for v in desc["items"]] == [3, 2]
    rest = api.get(f"/v1/networks/cell-a/versions?order=desc&limit=2&cursor="
                   f"{desc['next_cursor']}", headers=h).json()
    assert [v["number"] for v in rest["items"]] == [1] and rest["next_cursor"] is None
    asc = api.get("/v1/networks/cell-a/versions", headers=h).json()
    assert [v["number"] for v in asc["items"]] == [1, 2, 3]  # the default is unchanged
    c, _ = sign_in(app, keys["Sam"])
    page = c.get("/console/networks/cell-a").text
    assert re.findall(r'<li data-version="(\d+)"', page) == ["3", "2", "1"]
