"""End-to-end service benchmark: upload -> succeeded latency and throughput, over loopback.

Run: ``.venv/bin/python bench/bench_service.py [--mode embedded1,embedded2,distributed]
[--jobs 40] [--burst 60]``

For every mode the script starts the README's own command (``lvmcal serve``) as a
subprocess on a free loopback port, with a fresh database, and measures:

* **latency**: small self-calibrations (4 stations x 20 targets, the paper's layout) and
  200-point wMPS measurements (4 transmitters, against an active orientation version),
  uploaded one at a time; upload -> ``succeeded`` as seen by a client polling the job every
  20 ms (p50 / p95 / p99), and upload -> report ready (the job's ``report.html`` answers
  200) separately;
* **throughput**: ``--burst`` small self-calibrations uploaded at once; jobs per minute
  from the first upload to the last job succeeded;
* **liveness during uploads**: ``GET /v1/health/live`` p50 / p99 while another client
  uploads 3.5 MB sessions (goal p99 < 50 ms: the upload handler must not block the loop).

Modes: ``embedded1`` / ``embedded2`` (SQLite, 1 or 2 database-polling runners),
``distributed`` (PostgreSQL at ``--pg`` in a fresh database ``lvmcal_bench``, Redis db 5,
2 Celery worker processes). Everything runs on this machine; every loop is bounded in
count and time. Goals (issue 11): p95 < 1 s upload -> succeeded, >= 300 small jobs a
minute with 2 runners. Exit code 0 when the goals are met in every mode run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import Server, pct  # noqa: E402
from tests.support.sessions import (  # noqa: E402
    relative_lengths,
    selfcal_truth,
    selfcal_upload,
)
from tests.support.wmps_sessions import measure_upload, orientation_upload  # noqa: E402

REVIEWER = {"X-Actor": "bench.reviewer", "X-Roles": "reviewer"}
POLL_S = 0.02
DEADLINE_S = 120.0


def _selfcal_body(network: str, k: int) -> bytes:
    rng = np.random.default_rng(1000 + k)
    st, home, tg = selfcal_truth(rng, m=20)
    body = selfcal_upload(network, relative_lengths(st, home, tg, 0.001, rng), 0.001,
                          nominal=st + rng.uniform(-100, 100, st.shape))
    return json.dumps(body).encode()


def _wait(c: httpx.Client, job_id: str, t0: float) -> tuple[str, float]:
    while time.perf_counter() - t0 < DEADLINE_S:
        st = c.get(f"/v1/jobs/{job_id}").json()["status"]
        if st in ("succeeded", "failed"):
            return st, time.perf_counter() - t0
        time.sleep(POLL_S)
    return "timeout", time.perf_counter() - t0


def _report_ready(c: httpx.Client, job_id: str, t0: float) -> float | None:
    while time.perf_counter() - t0 < DEADLINE_S:
        if c.get(f"/v1/jobs/{job_id}/report.html").status_code == 200:
            return time.perf_counter() - t0
        time.sleep(POLL_S)
    return None


def _upload(c: httpx.Client, raw: bytes) -> str:
    r = c.post("/v1/sessions", content=raw, headers={"Content-Type": "application/json"})
    r.raise_for_status()
    return r.json()["job"]["id"]


def _latency(c: httpx.Client, bodies: list[bytes]) -> dict:
    done, ready, failed = [], [], 0
    for raw in bodies:
        t0 = time.perf_counter()
        job_id = _upload(c, raw)
        st, dt = _wait(c, job_id, t0)
        if st != "succeeded":
            failed += 1
            continue
        done.append(dt)
        rr = _report_ready(c, job_id, t0)
        if rr is not None:
            ready.append(rr)
    return {"n": len(bodies), "failed": failed,
            "p50_s": pct(done, 50), "p95_s": pct(done, 95), "p99_s": pct(done, 99),
            "report_ready_p50_s": pct(ready, 50), "report_ready_p95_s": pct(ready, 95)}


def _throughput(c: httpx.Client, bodies: list[bytes]) -> dict:
    t0 = time.perf_counter()
    ids = [_upload(c, raw) for raw in bodies]
    pending, failed = set(ids), 0
    while pending and time.perf_counter() - t0 < DEADLINE_S * 3:
        for j in list(pending):
            st = c.get(f"/v1/jobs/{j}").json()["status"]
            if st in ("succeeded", "failed"):
                pending.discard(j)
                failed += st == "failed"
        time.sleep(0.05)
    dt = time.perf_counter() - t0
    return {"n": len(ids), "failed": failed, "unfinished": len(pending), "seconds": dt,
            "jobs_per_minute": 60.0 * (len(ids) - len(pending)) / dt}


def _wmps_setup(c: httpx.Client) -> list[bytes]:
    assert c.post("/v1/networks", json={"id": "wm", "name": "bench wMPS",
                                        "kind": "wmps"}).status_code == 201
    sc, up = orientation_upload("wm", seed=2)
    job_id = _upload(c, json.dumps(up).encode())
    if _wait(c, job_id, time.perf_counter())[0] != "succeeded":
        raise RuntimeError("wMPS orientation job failed")
    base = "/v1/networks/wm/versions/1"
    r = c.post(base + "/approve", headers=REVIEWER,
               json={"meaning": "bench: approved for use",
                     "override": {"reason": "benchmark data, verdict not reviewed"}})
    if r.status_code >= 400:  # servers without the override field
        r = c.post(base + "/approve", headers=REVIEWER, json={"meaning": "bench: approved"})
    r.raise_for_status()
    r = c.post(base + "/activate", headers=REVIEWER,
               json={"override": {"reason": "benchmark data, verdict not reviewed"}})
    if r.status_code >= 400:
        r = c.post(base + "/activate", headers=REVIEWER, json={})
    r.raise_for_status()
    rng = np.random.default_rng(5)
    return [json.dumps(measure_upload("wm", sc.transmitters_true, rng, n_points=200)[1]).encode()
            for _ in range(5)]


def _liveness_during_uploads(c: httpx.Client, n_uploads: int = 6) -> dict:
    """p50 / p99 of GET /v1/health/live (polled every 10 ms) while another client uploads
    large sessions (a 4 x 40,000 self-calibration, about 3.5 MB of JSON) one after another."""
    import threading

    rng = np.random.default_rng(77)
    st, home, tg = selfcal_truth(rng, m=40_000)
    big = json.dumps(selfcal_upload("cell", relative_lengths(st, home, tg, 0.001, rng), 0.001,
                                    nominal=st)).encode()
    done = threading.Event()

    def uploader() -> None:
        with httpx.Client(base_url=str(c.base_url), timeout=120) as u:
            for _ in range(n_uploads):
                u.post("/v1/sessions", content=big, params={"rerun": "true"},  # stored each time
                       headers={"Content-Type": "application/json"})
        done.set()

    th = threading.Thread(target=uploader)
    th.start()
    lat: list[float] = []
    t_end = time.perf_counter() + 120
    while not done.is_set() and time.perf_counter() < t_end:
        t = time.perf_counter()
        c.get("/v1/health/live")
        lat.append(time.perf_counter() - t)
        time.sleep(0.01)
    th.join(timeout=120)
    return {"upload_bytes": len(big), "uploads": n_uploads, "probes": len(lat),
            "p50_ms": 1e3 * pct(lat, 50), "p99_ms": 1e3 * pct(lat, 99),
            "max_ms": 1e3 * max(lat, default=float("nan"))}


def run_mode(mode: str, args) -> dict:
    srv = Server(mode, args.pg, args.redis, workers=1 if mode == "embedded1" else 2,
                 db_name="lvmcal_bench")
    try:
        with httpx.Client(base_url=srv.base, timeout=30) as c:
            assert c.post("/v1/networks", json={"id": "cell", "name": "bench",
                                                "kind": "multilateration"}).status_code == 201
            warm = _latency(c, [_selfcal_body("cell", -1)])  # imports, caches
            out = {"mode": mode, "warm_up_s": warm["p50_s"],
                   "selfcal": _latency(c, [_selfcal_body("cell", k)
                                           for k in range(args.jobs)])}
            out["wmps_measure"] = _latency(c, _wmps_setup(c))
            out["burst"] = _throughput(c, [_selfcal_body("cell", 10_000 + k)
                                           for k in range(args.burst)])
            if not args.no_liveness:
                out["liveness"] = _liveness_during_uploads(c)
            return out
    finally:
        srv.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mode", default="embedded1,embedded2,distributed")
    ap.add_argument("--jobs", type=int, default=40)
    ap.add_argument("--burst", type=int, default=60)
    ap.add_argument("--no-liveness", action="store_true",
                    help="skip the liveness-during-large-uploads probe")
    ap.add_argument("--pg", default="postgresql+psycopg://postgres@127.0.0.1:5432")
    ap.add_argument("--redis", default="redis://127.0.0.1:6379/5")
    args = ap.parse_args()
    print(f"# {platform.node()} {os.cpu_count()} cores, load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    ok = True
    for mode in args.mode.split(","):
        r = run_mode(mode, args)
        s, w, b = r["selfcal"], r["wmps_measure"], r["burst"]
        goals = s["p95_s"] < 1.0 and w["p95_s"] < 1.0 and not (s["failed"] or w["failed"])
        if mode != "embedded1":
            goals &= b["jobs_per_minute"] >= 300 and not b["unfinished"]
        print(f"{mode}: selfcal p50/p95/p99 {s['p50_s']:.3f}/{s['p95_s']:.3f}/"
              f"{s['p99_s']:.3f} s (report ready p50 {s['report_ready_p50_s']:.2f} s); "
              f"wMPS 200 pts p50/p95 {w['p50_s']:.3f}/{w['p95_s']:.3f} s; "
              f"burst of {b['n']}: {b['jobs_per_minute']:.0f} jobs/min "
              f"({b['failed']} failed, {b['unfinished']} unfinished)")
        if "liveness" in r:
            lv = r["liveness"]
            print(f"  liveness during {lv['uploads']} uploads of {lv['upload_bytes'] / 1e6:.1f} "
                  f"MB: p50 {lv['p50_ms']:.1f} ms, p99 {lv['p99_ms']:.1f} ms")
            goals &= lv["p99_ms"] < 50
        print(json.dumps(r))
        ok &= goals
    print(f"targets: {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
