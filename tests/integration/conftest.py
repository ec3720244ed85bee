"""Live fixtures: real worker processes (embedded runner, or Celery when a broker is given)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable

import pytest

from service.settings import get_settings
from tests.conftest import BROKER_URL, ROOT


@pytest.fixture
def live_env(env, monkeypatch) -> dict[str, str]:
    """``env`` plus the broker in distributed mode (the in-test API then publishes to it)."""
    values = dict(env)
    if BROKER_URL:
        import redis

        redis.Redis.from_url(BROKER_URL).flushdb()
        values["LVMCAL_BROKER_URL"] = BROKER_URL
        monkeypatch.setenv("LVMCAL_BROKER_URL", BROKER_URL)
        get_settings.cache_clear()
        from workers.celery_app import get_celery, get_publisher

        get_celery.cache_clear()
        get_publisher.cache_clear()
    yield values
    if BROKER_URL:
        from workers.celery_app import get_celery

        get_celery.cache_clear()


def worker_command() -> list[str]:
    if BROKER_URL:
        return [sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker",
                "--pool", "prefork", "--concurrency", "1", "--loglevel", "INFO",
                "--without-gossip", "--without-mingle",
                "--without-heartbeat", "-n", f"test-{uuid.uuid4().hex[:6]}@%h"]
    return [sys.executable, "-m", "service.cli", "worker"]


@pytest.fixture
def start_worker(live_env, tmp_path) -> Callable[..., subprocess.Popen]:
    """Start a worker process with the test's settings (plus ``extra`` variables)."""
    procs: list[subprocess.Popen] = []

    def start(**extra: str) -> subprocess.Popen:
        env = {**os.environ, **live_env, **extra}
        log = open(tmp_path / f"worker-{len(procs)}.log", "wb")
        p = subprocess.Popen(worker_command(), env=env, cwd=ROOT, stdout=log,
                             stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
    for f in sorted(tmp_path.glob("worker-*.log")):
        sys.stderr.write(f"--- {f.name}\n{f.read_text(errors='replace')[-3000:]}\n")


def kill_hard(p: subprocess.Popen) -> None:
    """SIGKILL the worker and its pool children at once, as a machine dying would."""
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(10)


def wait_for(predicate: Callable[[], object], timeout: float = 60, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_serve(live_env: dict[str, str], tmp_path, port: int) -> subprocess.Popen:
    """``lvmcal serve --port PORT`` (the README's run command) in its own process group,
    logging to tmp_path/serve.log; returns once the API answers ready."""
    import httpx

    log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port)],
                            env={**os.environ, **live_env}, cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)

    def ready():
        try:
            return httpx.get(f"http://127.0.0.1:{port}/v1/health/ready",
                             timeout=2).status_code == 200
        except httpx.HTTPError:
            return proc.poll() is not None and "exited"  # stop waiting for a dead server

    state = wait_for(ready, 60, "the API to be ready")
    assert state is True, (tmp_path / "serve.log").read_text(errors="replace")[-3000:]
    return proc

