"""Load test: many distinct uploads from concurrent clients; nothing lost, nothing doubled.

Run: ``.venv/bin/python bench/bench_load.py [--mode embedded,distributed] [--uploads 1000]
[--clients 16]``

For every mode the script starts the README's own command (``lvmcal serve``) on a free
loopback port with a fresh database, creates a network, runs the documented
self-calibration example, approves and activates its version, then ``--clients`` threads
(one ``httpx.Client`` each) upload ``--uploads`` distinct small sessions between them (a
4-point ``multilateration.measure`` against the active version; each upload's lengths carry
their own seeded noise, so every body is distinct bytes). Each client uploads, then polls
its job every 20 ms until it is finished, then uploads the next (closed loop).

Recorded per mode:

* **lost**: uploads answered 202 whose job never reached ``succeeded`` / ``failed`` within
  the deadline; **failed** jobs; **5xx** answers (any request); other non-202 answers;
* **duplicated**: from the database after the run: jobs per session, results per job,
  ``job.succeeded`` audit events per job, jobs started more than once (``attempts > 1``),
  and jobs in the database that no client was told about;
* p50 / p95 / p99 of the upload (POST -> 202) and of upload -> ``succeeded`` (as the polling
  client sees it); throughput (jobs a minute, first upload to last success);
* **broker messages per job** (distributed): every ``LPUSH`` / ``RPUSH`` to the Redis db of
  the run, read with ``MONITOR`` (kombu publishes one push per message), by queue (jobs,
  reports); divided by the number of jobs.

Modes: ``embedded`` (SQLite, ``lvmcal serve`` defaults: one job runner and the report
renderer), ``distributed`` (PostgreSQL at ``--pg``, fresh database ``lvmcal_load``; Redis
``--redis`` (db 15 by default), flushed first; ``lvmcal serve --workers 2``: two Celery job
workers plus one report worker). Exit code 0 when lost, duplicated and 5xx are all 0.
"""

from __future__ import annotations

import argparse
import collections
import copy
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import Server, pct  # noqa: E402
from service.api.examples import NETWORK_EXAMPLES, UPLOAD_EXAMPLES  # noqa: E402

REVIEWER = {"X-Actor": "load.reviewer", "X-Roles": "reviewer"}
SUBMITTER = {"X-Actor": "load.mes", "X-Roles": "submitter"}
POLL_S = 0.02
JOB_DEADLINE_S = 300.0
DB_NAME = "lvmcal_load"


class BrokerCounter:
    """Counts the pushes (one per published message) to one Redis db with MONITOR."""

    def __init__(self, redis_url: str):
        import redis

        self.url = redis_url
        self.db = redis.Redis.from_url(redis_url).connection_pool.connection_kwargs.get("db", 0)
        self.counts: collections.Counter = collections.Counter()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._conn = redis.Redis.from_url(redis_url)
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()
        self._ready.wait(10)

    def _run(self) -> None:
        with self._conn.monitor() as m:
            self._ready.set()
            for cmd in m.listen():
                if self._stop.is_set():
                    return
                if int(cmd.get("db", -1)) != self.db:
                    continue
                parts = cmd["command"].split(" ", 2)
                if parts[0].upper() in ("LPUSH", "RPUSH") and len(parts) > 1:
                    self.counts[parts[1].split("\\x06")[0]] += 1

    def stop(self) -> dict:
        self._stop.set()
        import redis

        redis.Redis.from_url(self.url).ping()  # one more command wakes the listener
        self._th.join(5)
        return dict(self.counts)


def _measure_bodies(n: int, network: str = "cell-7") -> list[bytes]:
    """n distinct 4-point measurements: the documented example with seeded noise."""
    base = UPLOAD_EXAMPLES["multilateration.measure"]["value"]
    out = []
    for k in range(n):
        rng = np.random.default_rng(10_000 + k)
        body = copy.deepcopy(base)
        body["network_id"] = network
        body["data"]["lengths"] = [[round(v + rng.normal(0, 0.0005), 5) for v in row]
                                   for row in base["data"]["lengths"]]
        body["data"]["point_ids"] = [f"P{k}-{i}" for i in range(4)]
        out.append(json.dumps(body).encode())
    assert len(set(out)) == n
    return out


def _wait(c: httpx.Client, job_id: str, t0: float, codes: collections.Counter) -> str:
    while time.perf_counter() - t0 < JOB_DEADLINE_S:
        r = c.get(f"/v1/jobs/{job_id}")
        codes[r.status_code] += 1
        if r.status_code == 200 and r.json()["status"] in ("succeeded", "failed"):
            return r.json()["status"]
        time.sleep(POLL_S)
    return "timeout"


def _prepare(c: httpx.Client) -> None:
    r = c.post("/v1/networks", json=NETWORK_EXAMPLES["multilateration"]["value"])
    assert r.status_code == 201, r.text
    r = c.post("/v1/sessions", json=UPLOAD_EXAMPLES["multilateration.selfcal"]["value"])
    assert r.status_code == 202, r.text
    job = r.json()["job"]["id"]
    st = _wait(c, job, time.perf_counter(), collections.Counter())
    assert st == "succeeded", st
    base = "/v1/networks/cell-7/versions/1"
    r = c.post(base + "/approve", headers=REVIEWER, json={"meaning": "load test: reviewed"})
    assert r.status_code == 200, r.text
    r = c.post(base + "/activate", headers=REVIEWER, json={})
    assert r.status_code == 200, r.text


def _load(base: str, bodies: list[bytes], clients: int) -> dict:
    lock = threading.Lock()
    it = iter(enumerate(bodies))
    accepted: dict[int, str] = {}
    status: dict[str, str] = {}
    upload_s: list[float] = []
    done_s: list[float] = []
    codes: collections.Counter = collections.Counter()
    errors: list[str] = []

    def client() -> None:
        local = collections.Counter()
        with httpx.Client(base_url=base, timeout=60, headers=SUBMITTER) as c:
            while True:
                with lock:
                    nxt = next(it, None)
                if nxt is None:
                    break
                k, raw = nxt
                t0 = time.perf_counter()
                try:
                    r = c.post("/v1/sessions", content=raw,
                               headers={"Content-Type": "application/json",
                                        "Idempotency-Key": f"load-{k}"})
                except httpx.HTTPError as e:  # no answer: counted, never retried blindly
                    with lock:
                        errors.append(f"upload {k}: {e!r}")
                    continue
                t_up = time.perf_counter() - t0
                local[("POST", r.status_code)] += 1
                if r.status_code != 202:
                    with lock:
                        errors.append(f"upload {k}: {r.status_code} {r.text[:200]}")
                    continue
                job = r.json()["job"]["id"]
                polls = collections.Counter()
                st = _wait(c, job, t0, polls)
                t_done = time.perf_counter() - t0
                for code, n in polls.items():
                    local[("GET", code)] += n
                with lock:
                    accepted[k] = job
                    status[job] = st
                    upload_s.append(t_up)
                    if st == "succeeded":
                        done_s.append(t_done)
        with lock:
            codes.update(local)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    by_status = collections.Counter(status.values())
    return {
        "uploads": len(bodies), "clients": clients, "accepted": len(accepted),
        "distinct_jobs": len(set(accepted.values())),
        "succeeded": by_status["succeeded"], "failed": by_status["failed"],
        "lost": by_status["timeout"],
        "http_5xx": sum(n for (_, code), n in codes.items() if code >= 500),
        "codes": {f"{m} {code}": n for (m, code), n in sorted(codes.items())},
        "errors": errors[:10], "seconds": wall,
        "jobs_per_minute": 60.0 * by_status["succeeded"] / wall,
        "upload_p50_s": pct(upload_s, 50), "upload_p95_s": pct(upload_s, 95),
        "upload_p99_s": pct(upload_s, 99),
        "succeeded_p50_s": pct(done_s, 50), "succeeded_p95_s": pct(done_s, 95),
        "succeeded_p99_s": pct(done_s, 99),
        "job_ids": sorted(set(accepted.values())),
    }


def _duplicates(db_url: str, job_ids: list[str]) -> dict:
    """What the database holds: more than one of anything per job is a duplicate."""
    import sqlalchemy as sa

    eng = sa.create_engine(db_url)
    q = {
        "sessions_with_several_jobs": "SELECT count(*) FROM (SELECT session_id FROM jobs "
                                      "GROUP BY session_id HAVING count(*) > 1) x",
        "jobs_with_several_results": "SELECT count(*) FROM (SELECT job_id FROM results "
                                     "GROUP BY job_id HAVING count(*) > 1) x",
        "jobs_succeeded_twice": "SELECT count(*) FROM (SELECT subject_id FROM audit_events "
                                "WHERE action = 'job.succeeded' GROUP BY subject_id "
                                "HAVING count(*) > 1) x",
        "jobs_started_twice": "SELECT count(*) FROM (SELECT subject_id FROM audit_events "
                              "WHERE action = 'job.started' GROUP BY subject_id "
                              "HAVING count(*) > 1) x",
        "jobs_attempted_twice": "SELECT count(*) FROM jobs WHERE attempts > 1",
        "measure_jobs": "SELECT count(*) FROM jobs WHERE kind = 'multilateration.measure'",
        "measure_results": "SELECT count(*) FROM results r JOIN jobs j ON j.id = r.job_id "
                           "WHERE j.kind = 'multilateration.measure'",
    }
    with eng.connect() as c:
        out = {k: int(c.execute(sa.text(v)).scalar_one()) for k, v in q.items()}
        in_db = {row[0] for row in c.execute(sa.text(
            "SELECT id FROM jobs WHERE kind = 'multilateration.measure'"))}
    eng.dispose()
    out["jobs_no_client_was_told_about"] = len(in_db - set(job_ids))
    out["accepted_jobs_missing_in_db"] = len(set(job_ids) - in_db)
    out["duplicated"] = (out["sessions_with_several_jobs"] + out["jobs_with_several_results"]
                         + out["jobs_succeeded_twice"] + out["jobs_no_client_was_told_about"])
    return out


def run_mode(mode: str, args) -> dict:
    workers = 2 if mode == "distributed" else args.embedded_workers
    srv = Server(mode, args.pg, args.redis, workers=workers, db_name=DB_NAME, prefix="lvmcal-load-")
    try:
        with httpx.Client(base_url=srv.base, timeout=60) as c:
            _prepare(c)
        bodies = _measure_bodies(args.uploads)
        counter = BrokerCounter(args.redis) if mode == "distributed" else None
        load1 = os.getloadavg()
        res = _load(srv.base, bodies, args.clients)
        res["load_average_before"] = load1
        res["load_average_after"] = os.getloadavg()
        if counter is not None:
            time.sleep(1.0)  # the last report messages of the last jobs
            pushes = counter.stop()
            res["broker_pushes"] = pushes
            total = sum(pushes.values())
            jobs_q = sum(v for k, v in pushes.items() if k == "lvmcal")
            res["broker_messages_per_job"] = total / max(res["accepted"], 1)
            res["broker_job_messages_per_job"] = jobs_q / max(res["accepted"], 1)
        res["database"] = _duplicates(srv.db_url, res.pop("job_ids"))
        return {"mode": mode, **res}
    finally:
        srv.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mode", default="embedded,distributed")
    ap.add_argument("--uploads", type=int, default=1000)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--embedded-workers", type=int, default=None,
                    help="job runners of the embedded mode (default: lvmcal serve's)")
    ap.add_argument("--pg", default="postgresql+psycopg://postgres@127.0.0.1:5432")
    ap.add_argument("--redis", default="redis://127.0.0.1:6379/15")
    args = ap.parse_args()
    print(f"# {platform.node()} {os.cpu_count()} cores, load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    ok = True
    for mode in args.mode.split(","):
        r = run_mode(mode, args)
        d = r["database"]
        good = not (r["lost"] or d["duplicated"] or r["http_5xx"] or r["failed"]
                    or r["accepted"] != r["uploads"] or d["accepted_jobs_missing_in_db"])
        line = (f"{mode}: {r['uploads']} uploads from {r['clients']} clients in "
                f"{r['seconds']:.1f} s ({r['jobs_per_minute']:.0f} jobs/min): accepted "
                f"{r['accepted']}, succeeded {r['succeeded']}, failed {r['failed']}, lost "
                f"{r['lost']}, duplicated {d['duplicated']}, 5xx {r['http_5xx']}; upload "
                f"p50/p95/p99 {1e3 * r['upload_p50_s']:.0f}/{1e3 * r['upload_p95_s']:.0f}/"
                f"{1e3 * r['upload_p99_s']:.0f} ms; upload -> succeeded p50/p95/p99 "
                f"{r['succeeded_p50_s']:.3f}/{r['succeeded_p95_s']:.3f}/"
                f"{r['succeeded_p99_s']:.3f} s")
        if "broker_messages_per_job" in r:
            line += (f"; broker messages per job {r['broker_messages_per_job']:.2f} "
                     f"(job queue {r['broker_job_messages_per_job']:.2f})")
        print(line)
        print(json.dumps(r))
        ok &= good
    print(f"load test: {'clean' if ok else 'NOT clean'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
