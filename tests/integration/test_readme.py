"""The README's walk-through runs as written: every ```bash block marked
``<!-- walkthrough -->`` is run, in order, in one bash process against ``lvmcal serve``
(started here on a free port; the blocks' ``scripts/serve &`` line is that server), and what
the README says the reader sees is checked on the server afterwards."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys

import httpx

from tests.conftest import ROOT
from tests.integration.conftest import free_port, start_serve, wait_for

AUDITOR = {"X-Actor": "audrey", "X-Roles": "auditor"}

MARK = "<!-- walkthrough -->"


def walkthrough_blocks(text: str) -> list[str]:
    """The marked bash blocks of README.md, in order."""
    return re.findall(re.escape(MARK) + r"\s*```bash\n(.*?)```", text, flags=re.S)


def test_readme_marks_its_walkthrough():
    blocks = walkthrough_blocks((ROOT / "README.md").read_text())
    assert len(blocks) >= 4
    assert blocks[0].lstrip().startswith("scripts/serve &")


def test_readme_walkthrough_runs_as_written(live_env, tmp_path):
    blocks = walkthrough_blocks((ROOT / "README.md").read_text())
    script = "\n".join(blocks)
    # the server: started here (same command), on a free port instead of 8000
    assert script.count("scripts/serve &") == 1
    script = script.replace("scripts/serve &", "", 1)
    port = free_port()
    script = script.replace("127.0.0.1:8000", f"127.0.0.1:{port}")
    env = {**os.environ, **live_env}
    proc = start_serve(live_env, tmp_path, port)
    base = f"http://127.0.0.1:{port}"
    try:
        run = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", script], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=600)
        out = run.stdout + run.stderr
        assert run.returncode == 0, out[-4000:]
        # what the README says the reader sees
        assert "verdict: PASS" in run.stderr, out[-3000:]
        assert "exit 1: verdict FAIL" in run.stdout, out[-3000:]
        assert '"verdict_not_pass"' in run.stdout, out[-3000:]
        with httpx.Client(base_url=base, timeout=30) as c:
            v1 = c.get("/v1/networks/cell-7/versions/1").json()
            assert v1["status"] == "active" and v1["qa_verdict"] == "pass", v1
            v8 = c.get("/v1/networks/cell-8/versions/1").json()
            assert v8["status"] == "active" and v8["qa_verdict"] == "fail", v8
            assert "25 um process budget" in (v8["review_override"] or ""), v8
            events = c.get("/v1/audit/events", params={"network_id": "cell-8"},
                           headers=AUDITOR).json()
            items = events["items"] if isinstance(events, dict) else events
            actions = {e["action"]: e for e in items}
            assert {"version.approved", "version.activated"} <= set(actions), actions.keys()
            assert "25 um" in json.dumps(actions["version.approved"]["details"])
            report = wait_for(lambda: (r := c.get("/v1/networks/cell-8/versions/1/report.json"))
                              .status_code == 200 and r.json(), 60, "the version report")
            assert report["verdict"]["status"] == "fail"
            assert "25 um process budget" in json.dumps(report)
        assert (open("/tmp/v1.pdf", "rb").read(5) == b"%PDF-")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        sys.stderr.write((tmp_path / "serve.log").read_text(errors="replace")[-3000:])
