"""The web console in a real headless browser, against a live ``lvmcal serve``.

The people, networks and sessions are tests/support/console_site.py's: Sam (submitter),
Rita (reviewer) and Rob (both) of plant-a, Bea (admin) of plant-b; cell-a with versions 1
and 2 by Sam and 3 by Rob, cell-f whose version 1 fails. Then, in the browser: sign in,
open a network, read a version's report, approve and activate as a reviewer (refused as a
submitter, refused for one's own version, an override for the FAIL), see the drift, compare
versions, filter jobs, verify the audit chain, and site B sees nothing of site A. A
screenshot is taken of each page.
"""

from __future__ import annotations

import struct

import httpx
import pytest

from tests.integration.conftest import free_port, start_serve, wait_for
from tests.support.console_site import auth, create_people, populate

pytestmark = pytest.mark.timeout(600)

#: POST a review form from inside the page (as a crafted form would), with the page's
#: CSRF token; returns [status, body]
POST_FROM_PAGE = """
const [action, fields, done] = [arguments[0], arguments[1], arguments[arguments.length - 1]];
const body = new URLSearchParams(fields);
body.set('csrf', document.querySelector('meta[name=csrf-token]').content);
fetch(action, {method: 'POST', body, redirect: 'manual'})
  .then(async r => done([r.status, await r.text()])).catch(e => done([0, String(e)]));
"""


@pytest.fixture
def console(env, tmp_path, monkeypatch):
    """A live service with keys, networks and finished self-calibrations; yields
    (base URL, keys)."""
    monkeypatch.setenv("LVMCAL_REPORTS_PDF", "0")  # the console shows the HTML
    keys = create_people()
    port = free_port()
    proc = start_serve({**env, "LVMCAL_REPORTS_PDF": "0"}, tmp_path, port)
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, timeout=30) as c:
            _populate(c, keys)
        yield base, keys
    finally:
        proc.terminate()
        proc.wait(30)


def _populate(c: httpx.Client, keys: dict[str, str]) -> None:
    jobs = [(keys[who], job) for who, job in populate(c, keys)]
    for key, job in jobs:  # in order: cell-a's versions are 1 (Sam), 2 (Sam), 3 (Rob)
        def ready(key=key, job=job):
            j = c.get(f"/v1/jobs/{job}", headers=auth(key)).json()
            assert j["status"] != "failed", j
            return j["status"] == "succeeded" and j["report"] == "ready" and j
        wait_for(ready, 180, f"job {job} and its report")
    verdicts = [c.get(f"/v1/networks/{n}/versions/{k}", headers=auth(keys["Rita"])).json()
                ["qa_verdict"] for n, k in (("cell-a", 1), ("cell-a", 2), ("cell-f", 1))]
    assert verdicts == ["pass", "pass", "fail"]
    for n in (1, 2, 3):  # the version documents are rendered after the job's
        wait_for(lambda n=n: c.get(f"/v1/networks/cell-a/versions/{n}",
                                   headers=auth(keys["Rita"])).json()["report"] == "ready",
                 120, f"report of cell-a v{n}")
    wait_for(lambda: c.get("/v1/networks/cell-f/versions/1", headers=auth(keys["Rita"])
                           ).json()["report"] == "ready", 120, "report of cell-f v1")


# ------------------------------------------------------------------------------ helpers
def _el(driver, css: str):
    from selenium.webdriver.common.by import By

    return driver.find_element(By.CSS_SELECTOR, css)


def _els(driver, css: str):
    from selenium.webdriver.common.by import By

    return driver.find_elements(By.CSS_SELECTOR, css)


def _sign_in(driver, base: str, key: str, path: str = "/console/") -> None:
    driver.delete_all_cookies()
    driver.get(base + path)
    assert "/console/sign-in" in driver.current_url  # no session: the sign-in page
    _el(driver, "#api-key").send_keys(key)
    _click_and_wait(driver, "#sign-in")
    assert _el(driver, "#actor-name").text, driver.page_source[:2000]


def _click_and_wait(driver, css: str) -> None:
    """Click ``css`` and wait until the browser has left the page (the next one loads)."""
    from selenium.webdriver.support.expected_conditions import staleness_of
    from selenium.webdriver.support.wait import WebDriverWait

    page = _el(driver, "html")
    _el(driver, css).click()
    WebDriverWait(driver, 30).until(staleness_of(page))


def _submit(driver, form: str, **fields: str) -> None:
    for name, value in fields.items():
        box = _el(driver, f"{form} [name={name}]")
        box.clear()
        box.send_keys(value)
    _click_and_wait(driver, f"{form} button[type=submit]")


def _post_from_page(driver, action: str, **fields: str) -> tuple[int, str]:
    status, body = driver.execute_async_script(POST_FROM_PAGE, action, fields)
    return status, body


def _png_size(path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", path
    return struct.unpack(">II", head[16:24])


# -------------------------------------------------------------------------------- tests
def test_console_end_to_end(browser, console, shots):
    base, keys = console
    browser.set_script_timeout(30)
    try:
        _walk_through(browser, base, keys, shots)
    except Exception as exc:  # say where the browser was
        shots(browser, "failure")
        raise AssertionError(f"{exc!r}\nat {browser.current_url}\n"
                             f"{browser.page_source[:4000]}") from exc


def _walk_through(d, base: str, keys: dict[str, str], shots) -> None:

    # sign-in: a wrong key is refused on the page; the cookie is HttpOnly and Secure
    d.delete_all_cookies()
    d.get(base + "/console/networks/cell-a")
    assert "/console/sign-in" in d.current_url
    shots(d, "sign-in")
    _el(d, "#api-key").send_keys("lvmcal_0123456789abcdef_" + "x" * 43)
    _click_and_wait(d, "#sign-in")
    assert "unknown API key" in _el(d, "#sign-in-error").text

    # Sam, a submitter, by keyboard alone: the key field has the focus, Enter signs in;
    # the first Tab stop is the skip link, which moves the focus to the content
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.expected_conditions import staleness_of
    from selenium.webdriver.support.wait import WebDriverWait

    d.delete_all_cookies()
    d.get(base + "/console/")
    # autofocus is applied once the page has rendered, which a loaded machine delays
    WebDriverWait(d, 15).until(
        lambda drv: drv.switch_to.active_element.get_attribute("id") == "api-key",
        "the API key field did not get the focus")
    form = _el(d, "html")
    d.switch_to.active_element.send_keys(keys["Sam"], Keys.ENTER)
    WebDriverWait(d, 30).until(staleness_of(form))
    ActionChains(d).send_keys(Keys.TAB).perform()
    assert d.switch_to.active_element.get_attribute("class") == "skip"
    ActionChains(d).send_keys(Keys.ENTER).perform()
    WebDriverWait(d, 15).until(
        lambda drv: drv.switch_to.active_element.get_attribute("id") == "main",
        "the skip link did not move the focus to the content")
    # networks of plant-a only, with active version and last verdict
    cookie = d.get_cookie("lvmcal_console")
    assert cookie["httpOnly"] and cookie["secure"] and cookie["sameSite"] == "Lax"
    assert d.execute_script("return document.cookie").find("lvmcal_console") == -1
    rows = {r.get_attribute("data-network"): r for r in _els(d, "#networks tbody tr")}
    assert set(rows) == {"cell-a", "cell-f"}
    assert "FAIL" in rows["cell-f"].find_element("css selector", ".last-verdict").text
    assert "PASS" in rows["cell-a"].find_element("css selector", ".last-verdict").text
    assert "none active" in rows["cell-a"].text

    # a submitter reads the report but may not review: no form, and the service says 403
    d.get(base + "/console/networks/cell-a/versions/1")
    assert "reviewer" in _el(d, "#review-refused").text
    assert not _els(d, "#approve-form")
    status, body = _post_from_page(d, "/console/networks/cell-a/versions/1/approve",
                                   meaning="looks fine to me",
                                   state=_el(d, "#state-hash").text)
    assert status == 403 and "may not do this" in body and "missing_role" in body
    d.switch_to.frame(_el(d, "iframe#report"))
    report_text = _el(d, "body").text
    d.switch_to.default_content()
    assert "PASS" in report_text and "cell-a" in report_text
    shots(d, "version-submitter")

    # Rita, a reviewer: approve v1 (meaning), activate it; then v2 supersedes it
    _sign_in(d, base, keys["Rita"], "/console/networks/cell-a/versions/1")
    assert "/versions/1" in d.current_url  # back where the sign-in was asked for
    _submit(d, "#approve-form", meaning="reviewed residuals and uncertainties; "
                                        "approved for production use")
    assert "approved" in _el(d, "#done").text
    assert "Rita" in _el(d, "#approval").text or "rita" in _el(d, "#approval").text
    _submit(d, "#activate-form", reason="first calibration of the cell")
    assert "active" in _el(d, "#done").text
    d.get(base + "/console/networks/cell-a/versions/2")
    _submit(d, "#approve-form", meaning="reviewed residuals and uncertainties; approved")
    _submit(d, "#activate-form", reason="shift recalibration")
    assert "activated" in _el(d, "#done").text
    shots(d, "version")

    # a stale form (the version moved on since the page was read) is refused with 412
    d.get(base + "/console/networks/cell-a/versions/3")
    stale = _el(d, "#state-hash").text
    status, _ = _post_from_page(d, "/console/networks/cell-a/versions/3/reject",
                                reason="wrong target set", state="0" * 64)
    assert status == 412
    assert _el(d, "#state-hash").text == stale

    # the networks now show their active versions
    d.get(base + "/console/networks")
    assert "v2" in _el(d, "#networks tr[data-network=cell-a]").text
    shots(d, "networks")

    # the history: timeline with status, verdict, approver and meaning; drift plot
    d.get(base + "/console/networks/cell-a")
    timeline = {li.get_attribute("data-version"): li for li in _els(d, "#timeline li")}
    assert timeline["1"].get_attribute("data-status") == "superseded"
    assert timeline["2"].get_attribute("data-status") == "active"
    assert "approved for production use" in timeline["1"].text
    assert "PASS" in timeline["2"].text
    assert _els(d, "#drift-plot svg")
    drift_rows = _els(d, "#drift-table tbody tr")
    assert len(drift_rows) >= 2 * 3  # v1->v2 and v2->v3, three estimated stations each
    assert "max_parameter_sigma" in _el(d, "#tolerances").text
    assert "mm" in _el(d, "#tolerances").text
    shots(d, "network")

    # diff of v2 against v1
    d.get(base + "/console/networks/cell-a/versions/2?compare=1")
    assert "From v1 to v2" in _el(d, "#diff-summary").text
    assert len(_els(d, "#diff-stations tbody tr")) >= 3
    shots(d, "diff")

    # a FAIL needs a written override to be approved
    d.get(base + "/console/networks/cell-f/versions/1")
    assert "FAIL" in _el(d, "#override-needed").text
    _submit(d, "#approve-form", meaning="reviewed residuals and uncertainties",
            override="the 1 nm sigma tolerance is a typing error; 45 um meets the fixture's 0.1 mm")
    assert "approved" in _el(d, "#done").text
    assert "typing error" in _el(d, ".override").text
    shots(d, "override")

    # jobs, filterable; times with their offset, durations in s
    d.get(base + "/console/jobs")
    assert len(_els(d, "#jobs tbody tr")) == 4  # plant-a's four, not plant-b's
    _el(d, "#f-network").send_keys("cell-f")
    _click_and_wait(d, "#filter-jobs")
    rows = _els(d, "#jobs tbody tr")
    assert len(rows) == 1 and "cell-f" in rows[0].text and "+00:00" in rows[0].text
    d.get(base + "/console/jobs?status=succeeded")
    shots(d, "jobs")

    # the audit chain: verify, then events by actor and by object
    d.get(base + "/console/audit")
    _click_and_wait(d, "#verify")
    result = _el(d, "#verification")
    assert result.get_attribute("data-valid") == "true", result.text
    assert "Valid" in result.text
    shots(d, "audit")
    _el(d, "#f-actor").send_keys("rita")
    _click_and_wait(d, "#filter-events")
    actors = {r.get_attribute("data-actor") for r in _els(d, "#events tbody tr")}
    assert actors == {"rita"}
    assert len(_els(d, "#events tbody tr")) >= 6  # 3 approvals, 2 activations, network ...

    # Rob created version 3: his own approval is not offered, and refused by the service
    _sign_in(d, base, keys["Rob"], "/console/networks/cell-a/versions/3")
    assert "four-eyes" in _el(d, "#own-version").text
    status, body = _post_from_page(d, "/console/networks/cell-a/versions/3/approve",
                                   meaning="my own work, approved",
                                   state=_el(d, "#state-hash").text)
    assert status == 403 and "self_approval" in body
    shots(d, "own-version")

    # site B: sees its own network only; site A's answer 404, its jobs and events are absent
    _sign_in(d, base, keys["Bea"])
    rows = [r.get_attribute("data-network") for r in _els(d, "#networks tbody tr")]
    assert rows == ["cell-b"]
    shots(d, "site-b")
    for path in ("/console/networks/cell-a", "/console/networks/cell-a/versions/1",
                 "/console/networks/cell-a/versions/1/report.html"):
        d.get(base + path)
        assert "404" in d.title and "not found" in _el(d, "#error-detail").text, path
    d.get(base + "/console/jobs")
    assert {r.find_element("css selector", "td").text for r in _els(d, "#jobs tbody tr")} \
        == {"cell-b"}
    d.get(base + "/console/audit?network_id=cell-a")
    assert _els(d, "#no-events")
    d.get(base + "/console/audit")
    assert all("cell-a" not in r.text and "cell-f" not in r.text
               for r in _els(d, "#events tbody tr"))

    # signing out ends the session on the server: the old cookie no longer opens a page
    old = d.get_cookie("lvmcal_console")["value"]
    _click_and_wait(d, "#sign-out")
    assert "signed out" in d.page_source
    r = httpx.get(base + "/console/networks", cookies={"lvmcal_console": old},
                  follow_redirects=False)
    assert r.status_code == 303 and "/console/sign-in" in r.headers["location"]

    for name in ("sign-in", "networks", "version-submitter", "version", "network", "diff",
                 "override", "jobs", "audit", "own-version", "site-b"):
        w, h = _png_size(shots.dir / f"{name}.png")
        assert w >= 1000 and h >= 300, (name, w, h)
