"""The README's run command (``lvmcal serve``) serves the API and processes real jobs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import httpx
import numpy as np

from tests.integration.conftest import free_port, start_serve, wait_for
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def test_serve_runs_api_and_worker(live_env, tmp_path):
    port = free_port()
    proc = start_serve(live_env, tmp_path, port)
    base = f"http://127.0.0.1:{port}"
    try:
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
