"""The README's walk-throughs run as written: every ```bash block marked
``<!-- walkthrough -->`` is run, in order, in one bash process against ``lvmcal serve``
(started here on a free port; the blocks' ``scripts/serve &`` line is that server), and what
the README says the reader sees is checked on the server afterwards, with keys of the
test's own."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import httpx

from tests.conftest import ROOT
from tests.integration.conftest import free_port, start_serve, wait_for

MARK = "<!-- walkthrough -->"
SITE = "plant-1"  # the README's site
RECEIVER_PORT = "127.0.0.1:8900"  # the README's webhook receiver


def walkthrough_blocks(text: str) -> list[str]:
    """The marked bash blocks of README.md, in order."""
    return re.findall(re.escape(MARK) + r"\s*```bash\n(.*?)```", text, flags=re.S)


def test_readme_marks_its_walkthrough():
    text = (ROOT / "README.md").read_text()
    blocks = walkthrough_blocks(text)
    assert len(blocks) >= 10
    assert blocks[0].lstrip().startswith("scripts/serve &")
    # every bash block of "Try it" is run: none is left for the reader to trust
    try_it = text[text.index("## Try it"):]
    try_it = try_it[:try_it.index("\n## ")]
    assert try_it.count("```bash") == len(blocks) == try_it.count(MARK)


def test_shipped_csv_example_is_what_the_generator_writes(tmp_path):
    subprocess.run([sys.executable, "examples/make_measure_session.py", "cell-7", "--csv",
                    str(tmp_path)], cwd=ROOT, check=True)
    for name in ("measure_envelope.json", "measure_lengths.csv"):
        assert (tmp_path / name).read_text() == (ROOT / "examples" / name).read_text(), name


def _key(site: str, roles: list[str]) -> dict[str, str]:
    """A key of the test's own (straight in the server's database), as headers."""
    from service.db.engine import unit_of_work
    from service.keys import create_key

    with unit_of_work() as db:
        _row, key = create_key(db, site=site, name="readme-check", roles=roles,
                               created_by="test")
    return {"Authorization": f"Bearer {key}"}


def _run_walkthrough(script: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    """bash -e -o pipefail in its own process group (background jobs die with it)."""
    proc = subprocess.Popen(["bash", "-e", "-o", "pipefail", "-c", script], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=600)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _jobs(c: httpx.Client, h: dict, network: str) -> dict[str, list[dict]]:
    items = c.get("/v1/jobs", params={"network_id": network, "limit": 100}, headers=h).json()
    out: dict[str, list[dict]] = {}
    for j in reversed(items["items"]):  # oldest first
        out.setdefault(j["kind"], []).append(j)
    return out


def _check(report: dict, check_id: str) -> dict:
    return next(c for c in report["checks"] if c["id"] == check_id)


def _report(c: httpx.Client, h: dict, job_id: str) -> dict:
    return wait_for(lambda: (r := c.get(f"/v1/jobs/{job_id}/report.json", headers=h))
                    .status_code == 200 and r.json(), 60, f"the report of job {job_id}")


def test_readme_walkthrough_runs_as_written(live_env, tmp_path):
    blocks = walkthrough_blocks((ROOT / "README.md").read_text())
    script = "\n".join(blocks)
    # the server: started here (same command), on a free port instead of 8000
    assert script.count("scripts/serve &") == 1
    script = script.replace("scripts/serve &", "", 1)
    port, receiver = free_port(), free_port()
    script = script.replace("127.0.0.1:8000", f"127.0.0.1:{port}")
    assert RECEIVER_PORT in script and " 8900 " in script
    script = script.replace(RECEIVER_PORT, f"127.0.0.1:{receiver}")
    script = script.replace("webhook_receiver.py 8900 ", f"webhook_receiver.py {receiver} ")
    # the README's /tmp files in this test's own directory (others may run it meanwhile)
    files = tmp_path / "tmp"
    files.mkdir()
    script = script.replace("/tmp/", f"{files}/")
    env = {k: v for k, v in os.environ.items()
           if k not in ("LVMCAL_URL", "LVMCAL_API_KEY", "LVMCAL_TOKEN")}
    (tmp_path / "config.toml").write_text("")  # not the developer's ~/.config/lvmcal
    env.update(live_env, LVMCAL_CONFIG=str(tmp_path / "config.toml"))
    proc = start_serve(live_env, tmp_path, port)
    base = f"http://127.0.0.1:{port}"
    try:
        run = _run_walkthrough(script, env)
        out, err = run.stdout, run.stderr
        (tmp_path / "walkthrough.stdout").write_text(out)  # kept for a look after a failure
        (tmp_path / "walkthrough.stderr").write_text(err)
        both = out + err
        assert run.returncode == 0, both[-4000:]
        with httpx.Client(base_url=base, timeout=30) as c:
            _check_outcomes(c, out, err, files)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        sys.stderr.write((tmp_path / "serve.log").read_text(errors="replace")[-3000:])


def _check_outcomes(c: httpx.Client, out: str, err: str, files: Path) -> None:
    """What the README says the reader sees."""
    tail = (out + err)[-3000:]
    h = _key(SITE, ["auditor"])
    # quick start (open mode): PASS, version 1 of demo, in site default
    demo = c.get("/v1/networks/demo/versions/1", headers=_key("default", ["auditor"])).json()
    assert demo["status"] == "candidate" and demo["qa_verdict"] == "pass", demo
    assert err.count("verdict: PASS") >= 3, tail  # demo, orientation, wMPS measurement
    assert "calibration version 1 created (candidate, QA PASS)" in err, tail
    # keys: closed to anonymous callers; plant-1 does not see the demo network
    assert "\n401\n" in out, tail
    assert c.get("/v1/networks").status_code == 401
    assert c.get("/v1/networks/demo", headers=h).status_code == 404
    roles = {k["name"]: k["roles"] for k in c.get("/v1/keys", headers=_key(SITE, ["admin"]))
             .json()["items"]}
    assert roles["ada admin"] == ["admin"] and roles["mes-cell-7"] == ["submitter"], roles
    assert roles["rita"] == ["reviewer"] and roles["audrey"] == ["auditor"], roles

    # cell 7: one self-calibration (the retry and the duplicate made no second job)
    jobs = _jobs(c, h, "cell-7")
    (selfcal,) = jobs["multilateration.selfcal"]
    assert selfcal["status"] == "succeeded" and selfcal["qa_verdict"] == "pass", selfcal
    assert selfcal["created_version"]["number"] == 1 and selfcal["created_by"] == "mes-cell-7"
    assert len(re.findall(r"(?:^|[}\]])202$", out, flags=re.M)) == 2, tail  # JSON and CSV
    # the submitter's approve: 403 missing_role; rita approved and activated
    assert "problems/missing_role" in out, tail
    v1 = c.get("/v1/networks/cell-7/versions/1", headers=h).json()
    assert v1["status"] == "active" and v1["qa_verdict"] == "pass", v1
    assert v1["reviewed_by"] == "rita", v1
    assert (files / "v1.pdf").read_bytes()[:5] == b"%PDF-"
    assert (files / "job.pdf").read_bytes()[:5] == b"%PDF-"

    # measurement with the active version: PASS, 24 of 24, version 1, E_n 0.93
    (measure, csv_measure) = jobs["multilateration.measure"]
    assert measure["status"] == "succeeded" and measure["qa_verdict"] == "pass", measure
    res = c.get(f"/v1/jobs/{measure['id']}/result", headers=h).json()
    assert res["summary"]["calibration_version"]["number"] == 1, res["summary"]
    assert (res["summary"]["points"], res["summary"]["points_ok"]) == (24, 24), res["summary"]
    assert res["summary"]["max_pdop"] <= 2.4
    refs = res["result"]["reference_checks"]
    assert round(max(r["en"] for r in refs), 2) == 0.93, refs
    errs = sorted(round(r["error_norm"] * 1000) for r in refs)
    assert errs[0] >= 21 and errs[-1] <= 46, errs
    rep = _report(c, h, measure["id"])
    assert _check(rep, "parameter_sigmas")["status"] == "pass"
    assert rep["verdict"]["status"] == "pass" and not rep["verdict"]["warnings"], rep["verdict"]

    # exports of the measurement and of version 1
    assert "row,point_id,status,x_mm,y_mm,z_mm\n1,TB1,ok,600.0118562638129," \
        "700.0233873987655,1500.0146268977342\n" in out, tail
    qif = (files / "jig.qif").read_text()
    assert qif.startswith("<?xml") and 'versionQIF="3.0.0"' in qif and "TB1" in qif, qif[:300]
    stations = out[out.index("station_id,role,x_mm"):].splitlines()[:6]
    assert stations[1].startswith("B1,station,0.0,0.0,0.0,,,"), stations
    assert [line.split(",")[:2] for line in stations[1:]] == [
        ["B1", "station"], ["B2", "station"], ["B3", "station"], ["B4", "station"],
        ["P0", "home"]], stations

    # cell 8: FAIL, refused, then approved and activated with the override
    assert "exit 1: verdict FAIL" in out, tail
    assert "problems/verdict_not_pass" in out, tail
    v8 = c.get("/v1/networks/cell-8/versions/1", headers=h).json()
    assert v8["status"] == "active" and v8["qa_verdict"] == "fail", v8
    assert "25 um process budget" in (v8["review_override"] or ""), v8
    events = c.get("/v1/audit/events", params={"network_id": "cell-8"}, headers=h).json()
    actions = {e["action"]: e for e in events["items"]}
    assert {"version.approved", "version.activated"} <= set(actions), actions.keys()
    assert "25 um" in json.dumps(actions["version.approved"]["details"])
    report = wait_for(lambda: (r := c.get("/v1/networks/cell-8/versions/1/report.json",
                                          headers=h)).status_code == 200 and r.json(),
                      60, "the version report")
    assert report["verdict"]["status"] == "fail"
    assert "25 um process budget" in json.dumps(report)

    # planning: PASS, ranked by the variance sum, the figures the README gives
    (plan,) = jobs["multilateration.plan"]
    assert plan["status"] == "succeeded" and plan["qa_verdict"] == "pass", plan
    comparison = c.get(f"/v1/jobs/{plan['id']}/result", headers=h).json()["result"]["comparison"]
    assert comparison["criterion"] == "sum_of_variances"
    assert comparison["ranking"] == ["as drawn", "B4 lower", "B4 higher"], comparison
    assert '["as drawn", "B4 lower", "B4 higher"]' in out, tail
    rows = {r["name"]: r for r in comparison["rows"]}
    assert [round(rows[n]["sum_of_variances"], 4) for n in comparison["ranking"]] == \
        [0.0022, 0.0030, 0.0072], rows
    assert round(rows["B4 lower"]["target_sigma_rms"], 3) == 0.028
    assert round(rows["as drawn"]["target_sigma_rms"], 3) == 0.035
    assert all(2.8 <= r["target_pdop_max"] < 2.95 for r in rows.values()), rows

    # CSV upload: the rows the README quotes; stored as multipart; 23 of 24 (SK07: too few
    # readings), PASS with a warning
    assert "\ntarget,B3,B1,B4,B2\nTB1,643.087273,-406.016657,980.687434,1422.405988\n" \
        "SK07,,110.080703,867.684309,843.919666\n" in out, tail
    assert csv_measure["status"] == "succeeded" and csv_measure["qa_verdict"] == "pass"
    sess = c.get(f"/v1/sessions/{csv_measure['session_id']}", headers=h).json()
    assert sess["content_type"].startswith("multipart/form-data; boundary="), sess
    res = c.get(f"/v1/jobs/{csv_measure['id']}/result", headers=h).json()
    assert (res["summary"]["points"], res["summary"]["points_ok"]) == (24, 23), res["summary"]
    assert res["summary"]["calibration_version"]["number"] == 1
    sk07 = res["result"]["point_ids"].index("SK07")
    assert res["result"]["status"][sk07] == 1 and res["result"]["points"][sk07][0] is None
    rep = _report(c, h, csv_measure["id"])
    assert rep["verdict"]["warnings"] == ["points_solved"], rep["verdict"]

    # wMPS: orientation version 1 active, measured with it
    wjobs = _jobs(c, h, "hall-2")
    (orient,) = wjobs["wmps.orientation"]
    assert orient["status"] == "succeeded" and orient["qa_verdict"] == "pass", orient
    w1 = c.get("/v1/networks/hall-2/versions/1", headers=h).json()
    assert w1["status"] == "active" and w1["qa_verdict"] == "pass", w1
    assert w1["kind"] == "wmps.orientation" and w1["reviewed_by"] == "rita", w1
    summary = c.get(f"/v1/jobs/{orient['id']}/result", headers=h).json()["summary"]
    assert round(summary["variance_factor"], 2) == 1.07 and summary["dof"] == 169, summary
    assert summary["n_rejected"] == 1 and round(summary["max_standardised_residual"], 2) == 3.08
    rep = _report(c, h, orient["id"])
    assert round(_check(rep, "parameter_sigmas")["value"], 3) == 0.037
    (wmeasure,) = wjobs["wmps.measure"]
    assert wmeasure["status"] == "succeeded" and wmeasure["qa_verdict"] == "pass", wmeasure
    summary = c.get(f"/v1/jobs/{wmeasure['id']}/result", headers=h).json()["summary"]
    assert summary["calibration_version"]["number"] == 1, summary
    assert (summary["points"], summary["points_ok"]) == (30, 30), summary
    assert round(summary["max_geometry"], 2) == 1.10, summary
    rep = _report(c, h, wmeasure["id"])
    for check_id in ("global_test", "max_standardised_residual", "geometry", "reference_points"):
        assert _check(rep, check_id)["status"] == "pass", check_id

    # retries: the same Idempotency-Key answered 200 with the job; the bare duplicate 409
    assert "\n200\n" in out and f"200: the original job {selfcal['id']}" in out, tail
    assert "problems/duplicate_session" in out, tail

    # audit: the auditor's view and the chain; the receiver got cell 7's events, signed
    assert ("network.created webhook.created session.uploaded job.started version.created "
            "job.succeeded version.approved version.activated session.uploaded") in out, tail
    verify = c.get("/v1/audit/verify", headers=h).json()
    assert verify["valid"] is True, verify
    assert re.search(r'"valid": ?true', out), tail
    got = [json.loads(line) for line in (files / "events.log").open()]
    cell7 = [(e["type"], e["subject"]) for e in got if e["network"] == "cell-7"]
    cell7_jobs = {j["id"] for kind in jobs.values() for j in kind}
    assert sorted(cell7) == sorted([("job.succeeded", j) for j in cell7_jobs] + [
        ("version.created", "version 1"), ("version.approved", "version 1"),
        ("version.activated", "version 1")]), got

    # operations: metrics without a key, the request id echoed
    assert re.search(r'^lvmcal_jobs\{.*status="succeeded".*\} 8\.0$', out, flags=re.M), tail
    assert re.search(r"^x-request-id: readme-1\s*$", out, flags=re.M | re.I), tail
