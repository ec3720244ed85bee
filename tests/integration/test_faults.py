"""Dependency faults on PostgreSQL + Redis + real Celery worker processes (issue 13).

These tests stop and kill their servers, so they run their OWN PostgreSQL and Redis on free
loopback ports in temporary directories (never the shared ones), an in-process uvicorn API
(with its reconciler) and Celery workers pointed at them. They run in ``.ci/run`` pass 2
(LVMCAL_TEST_BROKER_URL set) and are skipped without it, or without the server binaries.

Each asserts the database afterwards: every accepted job finished, one result per
succeeded job, at most one calibration version per job.

(SIGKILL of a worker mid-job: tests/integration/test_end_to_end.py, on the shared servers.)
"""

from __future__ import annotations

import glob
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine, func, select, text

from service.db.engine import reset_engine
from service.db.models import CalibrationVersion, Job, JobResult
from service.settings import get_settings
from tests.conftest import BROKER_URL, ROOT, alembic_upgrade
from tests.integration.conftest import free_port, kill_hard, wait_for, worker_command
from tests.service.test_dependency_errors import _serve
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload

PG_BIN = sorted(glob.glob("/usr/lib/postgresql/*/bin"))
REDIS = shutil.which("redis-server")

pytestmark = [
    pytest.mark.skipif(not BROKER_URL, reason="fault tests run with LVMCAL_TEST_BROKER_URL "
                       "(.ci/run pass 2: PostgreSQL + Redis + Celery)"),
    pytest.mark.skipif(not PG_BIN or not REDIS,
                       reason="needs PostgreSQL server binaries and redis-server"),
    pytest.mark.timeout(240),
]


def _as_postgres(cmd: list[str]) -> list[str]:
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else cmd


class OwnPostgres:
    """A throw-away PostgreSQL cluster on a free port (trust auth, loopback only)."""

    def __init__(self) -> None:
        self.bin = PG_BIN[-1]
        self.dir = Path(tempfile.mkdtemp(prefix="lvmcal-pg-"))
        self.data = self.dir / "data"
        self.port = free_port()
        if os.geteuid() == 0:
            shutil.chown(self.dir, "postgres")
        subprocess.run(_as_postgres([f"{self.bin}/initdb", "-D", str(self.data), "-A", "trust",
                                     "-U", "postgres", "--no-sync"]),
                       check=True, capture_output=True)
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def start(self) -> None:
        subprocess.run(_as_postgres([
            f"{self.bin}/pg_ctl", "-D", str(self.data), "-l", str(self.dir / "log"), "-w",
            "-t", "60", "start", "-o",
            f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1 -c fsync=off "
            "-c max_connections=100"]), check=True, capture_output=True)

    def stop(self, mode: str = "fast") -> None:
        subprocess.run(_as_postgres([f"{self.bin}/pg_ctl", "-D", str(self.data), "-m", mode,
                                     "-w", "stop"]), check=False, capture_output=True)

    def destroy(self) -> None:
        self.stop("immediate")
        shutil.rmtree(self.dir, ignore_errors=True)


class OwnRedis:
    """A redis-server on a free port without persistence (a restart loses every message)."""

    def __init__(self, tmp: Path) -> None:
        self.port, self.tmp, self.proc = free_port(), tmp, None
        self.url = f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        log = open(self.tmp / f"redis-{self.port}.log", "ab")
        self.proc = subprocess.Popen([REDIS, "--port", str(self.port), "--bind", "127.0.0.1",
                                      "--save", "", "--appendonly", "no", "--daemonize", "no"],
                                     stdout=log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        import redis

        client = redis.Redis(port=self.port, socket_connect_timeout=1)
        wait_for(lambda: _ping(client), 30, "redis to answer")

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)


def _ping(client) -> bool:
    try:
        return bool(client.ping())
    except Exception:
        return False


@pytest.fixture
def stack(tmp_path, monkeypatch):
    """Own PostgreSQL + Redis, the settings pointing at them, workers to start."""
    pg = OwnPostgres()
    pg.start()
    rd = OwnRedis(tmp_path)
    rd.start()
    values = {"LVMCAL_DATA_DIR": str(tmp_path / "data"), "LVMCAL_DATABASE_URL": pg.url,
              "LVMCAL_BROKER_URL": rd.url, "LVMCAL_HEARTBEAT_S": "0.5",
              "LVMCAL_STALE_AFTER_S": "3", "LVMCAL_RECONCILE_EVERY_S": "0.5",
              "LVMCAL_REQUEUE_AFTER_S": "5", "LVMCAL_REPORTS_PDF": "false"}
    for k, v in values.items():
        monkeypatch.setenv(k, v)
    get_settings.cache_clear()
    reset_engine()
    from workers import celery_app

    celery_app.get_celery.cache_clear()
    celery_app.get_publisher.cache_clear()
    alembic_upgrade(pg.url)
    procs: list[subprocess.Popen] = []

    def start_worker(**extra: str) -> subprocess.Popen:
        log = open(tmp_path / f"worker-{len(procs)}.log", "wb")
        cmd = [c if not c.startswith("test-") else f"fault-{uuid.uuid4().hex[:6]}@%h"
               for c in worker_command()]
        p = subprocess.Popen(cmd, env={**os.environ, **values, **extra}, cwd=ROOT,
                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(p)
        return p

    yield pg, rd, start_worker
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            kill_hard(p)
    rd.kill()
    reset_engine()
    pg.destroy()
    get_settings.cache_clear()
    celery_app.get_celery.cache_clear()
    celery_app.get_publisher.cache_clear()
    for f in sorted(tmp_path.glob("worker-*.log")):
        sys.stderr.write(f"--- {f.name}\n{f.read_text(errors='replace')[-2500:]}\n")


def _body(network: str, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    st, home, tg = selfcal_truth(rng, m=12)
    return selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001)


def _db_state(url: str) -> dict:
    eng = create_engine(url)
    try:
        with eng.connect() as c:
            statuses = dict(c.execute(select(Job.status, func.count()).group_by(Job.status))
                            .all())
            results = Counter(c.execute(select(JobResult.job_id)).scalars())
            versions = Counter(c.execute(select(CalibrationVersion.job_id)).scalars())
            jobs = c.scalar(select(func.count()).select_from(Job))
            errors = Counter((e or {}).get("reason") for e in c.execute(
                select(Job.error).where(Job.status == "failed")).scalars())
    finally:
        eng.dispose()
    return {"statuses": statuses, "results": results, "versions": versions, "jobs": jobs,
            "errors": errors}


def _assert_all_finished_once(url: str, accepted: set[str]) -> dict:
    state = _db_state(url)
    assert state["jobs"] == len(accepted), state  # every accepted job stored, no more
    done = state["statuses"].get("succeeded", 0)
    assert done + state["statuses"].get("failed", 0) == len(accepted), state  # finished
    # a failure is the session's own (its computation), never the outage's
    assert not set(state["errors"]) & {"internal_error", "too_many_attempts", None}, state
    assert len(state["results"]) == done and set(state["results"].values()) <= {1}, state
    assert set(state["versions"].values()) <= {1}, state["versions"]
    return state


def _all_done(url: str, n: int):
    def check():
        s = _db_state(url)
        return s["statuses"].get("succeeded", 0) + s["statuses"].get("failed", 0) >= n and s
    return check


def _network(http: httpx.Client, nid: str) -> None:
    r = http.post("/v1/networks", json={"id": nid, "name": nid, "kind": "multilateration"})
    assert r.status_code == 201, r.text


def test_redis_killed_with_jobs_queued_and_running_then_restarted(stack):
    pg, rd, start_worker = stack
    from service.api.app import create_app

    start_worker(LVMCAL_FAILPOINT_SLEEP_BEFORE_STORE_S="3")
    with _serve(create_app(reconciler=True)) as base, \
            httpx.Client(base_url=base, timeout=30) as http:
        _network(http, "cell-redis")
        accepted = set()
        for i in range(5):
            r = http.post("/v1/sessions", json=_body("cell-redis", 10 + i))
            assert r.status_code == 202, r.text
            accepted.add(r.json()["job"]["id"])
        wait_for(lambda: _db_state(pg.url)["statuses"].get("running"), 60,
                 "a worker to be running a job")
        rd.kill()  # queued messages and the running one's unacked copy are gone
        # uploads while the broker is down: accepted at once, sent later
        for i in range(2):
            r = http.post("/v1/sessions", json=_body("cell-redis", 20 + i))
            assert r.status_code == 202, r.text
            accepted.add(r.json()["job"]["id"])
        time.sleep(2)
        rd.start()  # same port, empty: the reconciler sees a new run_id
        wait_for(_all_done(pg.url, len(accepted)), 150, "every job to finish")
    _assert_all_finished_once(pg.url, accepted)


def test_postgres_stopped_while_clients_upload_and_poll(stack):
    pg, _rd, start_worker = stack
    from service.api.app import create_app

    start_worker()
    start_worker()
    seen: Counter[int | str] = Counter()
    accepted: set[str] = set()
    lock, stop = threading.Lock(), threading.Event()

    def client(k: int, base: str) -> None:
        seed = 1000 * (k + 1)
        mine: list[str] = []
        with httpx.Client(base_url=base, timeout=30) as http:
            while not stop.is_set():
                seed += 1
                try:
                    r = http.post("/v1/sessions", json=_body("cell-pg", seed),
                                  headers={"Idempotency-Key": f"c{k}-{seed}"})
                    with lock:
                        seen[r.status_code] += 1
                    if r.status_code == 202:
                        mine.append(r.json()["job"]["id"])
                        with lock:
                            accepted.add(mine[-1])
                    for job_id in mine[-3:]:
                        r = http.get(f"/v1/jobs/{job_id}")
                        with lock:
                            seen[r.status_code] += 1
                except httpx.HTTPError as exc:
                    with lock:
                        seen[type(exc).__name__] += 1
                stop.wait(0.2)

    with _serve(create_app(reconciler=True)) as base, \
            httpx.Client(base_url=base, timeout=30) as http:
        _network(http, "cell-pg")
        threads = [threading.Thread(target=client, args=(k, base)) for k in range(4)]
        for t in threads:
            t.start()
        try:
            wait_for(lambda: len(accepted) >= 4, 60, "uploads before the outage")
            pg.stop("fast")
            outage_start = dict(seen)
            time.sleep(20)
            during = Counter(seen) - Counter(outage_start)
            pg.start()
            time.sleep(5)  # clients keep going after the restart
        finally:
            stop.set()
            for t in threads:
                t.join(60)
        print(f"statuses seen: {dict(seen)}; during the outage: {dict(during)}; "
              f"accepted {len(accepted)}")
        assert set(seen) <= {200, 202, 503}, seen  # no 500, no connection error
        assert during[503] > 0, during  # the outage was seen, as 503
        wait_for(_all_done(pg.url, len(accepted)), 150, "every accepted job to finish")
        assert http.get("/v1/health/live").status_code == 200
    # also the jobs of uploads answered 503 after their commit, if any, are in accepted?
    eng = create_engine(pg.url)
    with eng.connect() as c:
        stored = set(c.execute(text("SELECT id FROM jobs")).scalars())
    eng.dispose()
    assert accepted <= stored
    _assert_all_finished_once(pg.url, stored)
