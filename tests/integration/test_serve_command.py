"""The README's run command (``lvmcal serve``) serves the API and processes real jobs."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys

import httpx
import numpy as np

from tests.conftest import ROOT
from tests.integration.conftest import wait_for
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_runs_api_and_worker(live_env, tmp_path):
    port = _free_port()
    log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port)],
                            env={**os.environ, **live_env}, cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        def ready():
            try:
                return httpx.get(base + "/v1/health/ready", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(ready, 60, "the API to be ready")
        with httpx.Client(base_url=base, timeout=30) as c:
            assert c.post("/v1/networks", json={"id": "cell-s", "name": "S",
                                                "kind": "multilateration"}).status_code == 201
            rng = np.random.default_rng(7)
            st, home, tg = selfcal_truth(rng, m=15)
            body = selfcal_upload("cell-s", relative_lengths(st, home, tg, 0.001, rng), 0.001,
                                  nominal=st + rng.uniform(-50, 50, st.shape))
            job_id = c.post("/v1/sessions", json=body).json()["job"]["id"]
            job = wait_for(lambda: (j := c.get(f"/v1/jobs/{job_id}").json())["status"]
                           in ("succeeded", "failed") and j, 90, "the job")
            assert job["status"] == "succeeded", job
            assert c.get(f"/v1/jobs/{job_id}/result").json()["result"]["converged"]
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
        # serve must have stopped its worker: nothing of its process group may survive
        try:
            os.killpg(proc.pid, 0)
            survivors = True
        except ProcessLookupError:
            survivors = False
        if survivors:
            os.killpg(proc.pid, signal.SIGKILL)
        assert not survivors, "lvmcal serve left worker processes behind"
        sys.stderr.write((tmp_path / "serve.log").read_text(errors="replace")[-3000:])
