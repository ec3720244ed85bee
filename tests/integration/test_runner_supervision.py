"""A job runner killed under ``lvmcal serve``: readiness fails, serve restarts the runner,
readiness recovers, and a job uploaded meanwhile finishes exactly once. Also: invalid
settings stop ``serve`` / ``api`` / ``worker`` at once, and the supervisor's back-off."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import httpx
import numpy as np
import pytest
from sqlalchemy import delete, func, select

from service.db.engine import get_engine
from service.db.models import JobResult, Runner
from tests.conftest import ROOT
from tests.integration.conftest import free_port, start_serve, wait_for
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def _job_runners() -> list[tuple[str, int]]:
    with get_engine().connect() as c:
        return [tuple(r) for r in c.execute(
            select(Runner.id, Runner.pid).where(Runner.role.in_(("jobs", "all")),
                                                Runner.stopped_at.is_(None)))]


def _stop(proc: subprocess.Popen, tmp_path) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
    sys.stderr.write((tmp_path / "serve.log").read_text(errors="replace")[-4000:])


def test_a_killed_runner_is_noticed_restarted_and_its_queue_served_once(live_env, tmp_path):
    with get_engine().begin() as c:  # rows of earlier tests (PostgreSQL: one database)
        c.execute(delete(Runner))
    # the restart waits longer than stale_after_s (3 s): the gap is visible to readiness
    env = {**live_env, "LVMCAL_RUNNER_RESTART_BACKOFF_S": "6"}
    port = free_port()
    proc = start_serve(env, tmp_path, port)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as c:
            assert c.post("/v1/networks", json={"id": "cell-k", "name": "K",
                                                "kind": "multilateration"}).status_code == 201
            (_name, pid), = wait_for(_job_runners, 30, "the job runner's heartbeat row")
            os.kill(pid, signal.SIGKILL)

            rng = np.random.default_rng(11)
            st, home, tg = selfcal_truth(rng, m=15)
            body = selfcal_upload("cell-k", relative_lengths(st, home, tg, 0.001, rng), 0.001,
                                  nominal=st + rng.uniform(-50, 50, st.shape))
            r = c.post("/v1/sessions", json=body)  # while no runner runs
            assert r.status_code == 202, r.text
            job_id = r.json()["job"]["id"]

            def not_ready():
                r = c.get("/v1/health/ready")
                return r.status_code == 503 and r.json()
            down = wait_for(not_ready, 30, "readiness to fail without a runner")
            assert "job_runners" in down["failed"], down
            assert c.get("/v1/health/live").status_code == 200

            def restarted():
                return [p for _, p in _job_runners() if p != pid]
            wait_for(restarted, 60, "serve to restart the job runner")
            wait_for(lambda: c.get("/v1/health/ready").status_code == 200, 60,
                     "readiness to recover")

            job = wait_for(lambda: (j := c.get(f"/v1/jobs/{job_id}").json())["status"]
                           in ("succeeded", "failed") and j, 120, "the job")
            assert job["status"] == "succeeded", job
            assert job["attempts"] == 1, job
        with get_engine().connect() as db:
            assert db.execute(select(func.count()).select_from(JobResult)
                              .where(JobResult.job_id == job_id)).scalar() == 1
    finally:
        _stop(proc, tmp_path)
    log = (tmp_path / "serve.log").read_text(errors="replace")
    assert f"(pid {pid}) exited with code -9; restarting in 6 s" in log
    # runners stopped by serve deregister; only the killed one's row is left (embedded)
    assert all(p == pid for _, p in _job_runners()), _job_runners()


@pytest.mark.parametrize("cmd", ["serve", "api", "worker"])
@pytest.mark.parametrize("bad", [{"LVMCAL_HEARTBEAT_S": "abc"},
                                 {"LVMCAL_HEARTBEAT_S": "3", "LVMCAL_STALE_AFTER_S": "3"},
                                 {"LVMCAL_DATABASE_URL": "no url at all"}])
def test_invalid_settings_stop_the_server_at_start_up(env, cmd, bad):
    r = subprocess.run([sys.executable, "-m", "service.cli", cmd, "--port", "1"]
                       if cmd != "worker" else [sys.executable, "-m", "service.cli", cmd],
                       env={**os.environ, **env, **bad}, cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"lvmcal {cmd}: invalid settings: ")
    assert next(iter(bad)) in line or "LVMCAL_STALE_AFTER_S" in line


def test_the_supervisor_restarts_with_backoff_and_stops_everything():
    from service.cli import RunnerSupervisor

    quick = [sys.executable, "-c", "raise SystemExit(3)"]
    slow = [sys.executable, "-c", "import time; time.sleep(600)"]
    sup = RunnerSupervisor({"dies": quick, "stays": slow}, backoff=(0.1, 0.4),
                           steady_s=600, poll_s=0.05).start()
    try:
        wait_for(lambda: sup.restarts["dies"] >= 4, 60, "four restarts")
        stays = sup.procs["stays"]
        assert sup.restarts["stays"] == 0 and stays.poll() is None
    finally:
        sup.stop()
    assert stays.poll() is not None, "stop() ends the runners"
    assert all(p.poll() is not None for p in sup.procs.values())
