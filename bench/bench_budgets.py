"""Work budgets per job kind: time and peak memory of one job over session sizes.

Run (from the repository root):

    .venv/bin/python bench/bench_budgets.py                 # every kind, ~15-25 min
    .venv/bin/python bench/bench_budgets.py --kinds selfcal  # one kind
    .venv/bin/python bench/bench_budgets.py --quick          # smoke run, small sizes
    .venv/bin/python bench/bench_budgets.py --limits         # only the cases at the limits

Each case is one job as the service runs it: a fresh SQLite database in a temporary
directory, the session uploaded through the API (``TestClient``, the same validation), then
``service.usecases.jobs.execute_job`` in a *fresh* process (parse the stored body, the kind's
runner with the options it uses, the JSON QA report, storing the result). Measured per case:
wall time of ``execute_job`` and the peak resident memory of that process
(``ru_maxrss``; a worker process holds the same imports). Cases above ``--timeout`` seconds
are killed and reported as such.

For every kind the script prints the cases, the work units of each case under the cost
model of :mod:`schemas.budgets` (the same function the upload validators use), a fit
``seconds ~ a + b * work`` over the cases and the limit check: the cases at the limits
(the largest accepted uploads, worst-case content) must finish within
``TARGET_S`` = job_time_limit_s / 10 (60 s) with a peak below ``TARGET_MB``. Exit code 0
when every limit case meets both.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the service's processes
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from schemas import budgets as B  # noqa: E402

TARGET_S = 60.0  # a tenth of the default job_time_limit_s (600 s)
TARGET_MB = 1024.0
SIGMA = 0.001  # mm
ANGLE_SIGMA = 1e-5  # rad


# --------------------------------------------------------------------------- sessions
def _rows(a: np.ndarray, digits: int = 6) -> list:
    """Wire rows, null for NaN, rounded to 1e-6 (far below the 1e-3 sigma: a compact body,
    the 16 MB body limit holds the largest sessions)."""
    return [[None if not np.isfinite(v) else round(float(v), digits) for v in row]
            for row in a]


def _meta(network: str, kind: str) -> dict:
    return {"network_id": network, "kind": kind, "measured_at": "2026-12-01T08:00:00Z",
            "operator": "bench"}


def _stations(n: int) -> tuple[np.ndarray, np.ndarray]:
    from metrology.multilateration.simulate import paper_layout, ring_layout

    if n == 4:
        return paper_layout()
    return ring_layout(n), np.array([1500.0, 1500.0, 2000.0])


def selfcal_body(network: str, m: int, n: int, *, trials: int = 0, gross: int = 0,
                 robust: str = "none", reject: bool = True, absolute: bool = False,
                 nominal: bool = True, iterations: int = 100, seed: int = 1) -> dict:
    """m targets seen by n stations (the paper's layout for n = 4, a ring otherwise), noise
    SIGMA, ``gross`` readings off by 30-100 sigma, nominal stations 100 mm off (or none:
    the engine's automatic multistart)."""
    from metrology.multilateration.simulate import perturb, random_targets, simulate_lengths

    rng = np.random.default_rng(seed)
    S, H = _stations(n)
    T = random_targets(m, rng)
    L, A = simulate_lengths(S, H, T, SIGMA, rng, absolute_sigma=SIGMA if absolute else None)
    if gross:
        idx = rng.choice(L.size, gross, replace=False)
        L.flat[idx] += rng.choice([-1.0, 1.0], gross) * rng.uniform(30, 100, gross) * SIGMA
    nom = perturb(S, 100.0, rng)
    data = {"stations": [{"id": f"B{i + 1}", **({"nominal": nom[i].tolist()} if nominal else {})}
                         for i in range(n)],
            "lengths": _rows(L), "sigma": SIGMA,
            "options": {"monte_carlo_trials": trials, "robust": robust,
                        "reject_outliers": reject, "max_iterations": iterations}}
    if absolute:
        data["absolute"] = _rows(A)
    return {**_meta(network, "multilateration.selfcal"), "data": data}


def measure_body(network: str, version: dict, m: int, *, seed: int = 2) -> dict:
    from metrology.multilateration.simulate import exact_lengths

    rng = np.random.default_rng(seed)
    p = version["parameters"]
    S, H = np.array(p["stations"]), np.array(p["home"])
    X = rng.uniform([200, 200, 700], [2800, 2800, 3300], (m, 3))
    L, _ = exact_lengths(S, H, X)
    L = L + rng.normal(0, SIGMA, L.shape)
    return {**_meta(network, "multilateration.measure"),
            "data": {"calibration_version": version["number"], "station_ids": p["station_ids"],
                     "lengths": _rows(L), "sigma": SIGMA}}


def plan_body(network: str, targets: int, grid: int, alternatives: int, n: int = 4, *,
              seed: int = 3) -> dict:
    """``targets`` planned targets, a volume grid of about ``grid`` points, ``alternatives``
    other layouts (the main one with B4 / the last station moved)."""
    from metrology.multilateration.simulate import random_targets

    rng = np.random.default_rng(seed)
    S, _ = _stations(n)
    T = random_targets(targets, rng)
    lo, hi = np.array([0.0, 0.0, 500.0]), np.array([3000.0, 3000.0, 3500.0])
    step = float(np.cbrt(np.prod(hi - lo) / max(grid, 1)))
    while np.prod(np.floor((hi - lo) / step) + 1) > grid:
        step *= 1.01

    def st(X: np.ndarray) -> list[dict]:
        return [{"id": f"B{i + 1}", "nominal": X[i].tolist()} for i in range(len(X))]

    alts = []
    for k in range(alternatives):
        X = S.copy()
        X[-1, 2] -= 100.0 * (k + 1)
        alts.append({"name": f"alt {k + 1}", "stations": st(X)})
    return {**_meta(network, "multilateration.plan"),
            "data": {"stations": st(S), "targets": T.tolist(), "sigma": SIGMA,
                     "volume": {"min": lo.tolist(), "max": hi.tolist(), "step": step},
                     "alternatives": alts}}


def _angles(theta: np.ndarray) -> list:
    """Scan angles rounded to 1e-9 rad (the noise is 1e-5 rad)."""
    return [[None if np.isnan(v) else round(float(v), 9) for v in pair] for pair in theta]


def orientation_body(network: str, receivers: int, transmitters: int, *, scans: int = 0,
                     gross: int = 0, seed: int = 4) -> tuple[list, dict]:
    """(true transmitters, upload): 12 control points and receivers - 12 free receivers;
    with ``scans`` > 0 every receiver gives that many repeated scans instead of one;
    ``gross`` scan angles off by 30-100 sigma."""
    from metrology.wmps import rotation_to_vector
    from metrology.wmps.simulate import calibration_scenario, simulate_scans

    rng = np.random.default_rng(seed)
    sc = calibration_scenario(rng, n_transmitters=transmitters, n_control=12,
                              n_free=max(receivers - 12, 0), sigma=ANGLE_SIGMA)
    ctrl = dict(zip(sc.control.receiver.tolist(), sc.control.xyz.tolist(), strict=True))
    theta = sc.theta.copy()
    if gross:
        ok = np.flatnonzero(np.isfinite(theta.ravel()))
        idx = rng.choice(ok, gross, replace=False)
        theta.flat[idx] += rng.choice([-1.0, 1.0], gross) * rng.uniform(30, 100, gross) \
            * ANGLE_SIGMA
    rep = (simulate_scans(sc.transmitters_true, sc.receivers, ANGLE_SIGMA, rng, n_scans=scans)
           if scans else None)
    recs = []
    for i, row in enumerate(theta):
        r: dict = {"id": f"R{i}"}
        if rep is None:
            r["angles"] = _angles(row)
        else:
            r["scans"] = [_angles(one) for one in rep[i]]
        if i in ctrl:
            r["control_point"] = {"coordinates": ctrl[i], "sigma": 0.02}
        recs.append(r)
    trs = [{"id": f"T{i + 1}", "planes": t.planes.tolist(),
            "nominal_pose": {"rotation_vector": rotation_to_vector(t.R).tolist(),
                             "translation": t.T.tolist()}}
           for i, t in enumerate(sc.transmitters_nominal)]
    return sc.transmitters_true, {**_meta(network, "wmps.orientation"),
                                  "data": {"transmitters": trs, "receivers": recs,
                                           "sigma_angle": ANGLE_SIGMA}}


def wmps_measure_body(network: str, transmitters: list, receivers: int, *,
                      weighting: str = "dynamic-nearest", seed: int = 5) -> dict:
    from tests.support.wmps_sessions import measure_upload

    _pts, body = measure_upload(network, transmitters, np.random.default_rng(seed),
                                n_points=receivers, weighting=weighting)
    body["data"]["calibration_version"] = 1
    for r in body["data"]["receivers"]:
        r["angles"] = [[None if v is None else round(v, 9) for v in pair] for pair in r["angles"]]
    return body


# --------------------------------------------------------------------------- child processes
def _lift_limits() -> None:
    """Measure beyond the budgets: every limit of schemas.budgets raised 1000-fold, before
    schemas.sessions (which reads them at import) is imported. Cases marked ``limit`` run
    with the real limits (and must be accepted by them)."""
    from dataclasses import fields, replace

    for kind, lim in B.LIMITS.items():
        B.LIMITS[kind] = replace(lim, **{f.name: getattr(lim, f.name) * 1000
                                         for f in fields(lim)})
    B.MAX_CELLS *= 1000


def _client():
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    return TestClient(create_app(reconciler=False))


def _post(c, body: dict) -> str:
    raw = json.dumps(body).encode()
    r = c.post("/v1/sessions", content=raw, headers={"Content-Type": "application/json"})
    if r.status_code != 202:
        raise SystemExit(f"upload refused: {r.status_code} {r.text[:2000]}")
    return r.json()["job"]["id"]


def child_setup(case: dict) -> dict:
    """Fresh database, network, calibration version (measure kinds), the case's upload."""
    from service.api import parsing
    from service.db.engine import reset_engine
    from service.settings import get_settings
    from service.usecases.jobs import execute_job
    from tests.conftest import alembic_upgrade

    parsing.INLINE_LIMIT = 1 << 40  # validate here: a parser process would not lift limits
    get_settings.cache_clear()
    reset_engine()
    alembic_upgrade(get_settings().sqlalchemy_url)
    kind = case["kind"]
    family = "wmps" if kind.startswith("wmps") else "multilateration"
    with _client() as c:
        r = c.post("/v1/networks", json={"id": "bench", "name": "bench", "kind": family})
        assert r.status_code == 201, r.text
        if kind == "multilateration.measure":
            job = _post(c, selfcal_body("bench", 60, case["n"]))
            assert execute_job(job, "bench-setup") == "succeeded"
            version = c.get("/v1/networks/bench/versions/1").json()
            params = c.get("/v1/networks/bench/versions/1").json()
            version = {"number": 1, "parameters": params.get("parameters") or version}
            body = measure_body("bench", version, case["m"])
        elif kind == "wmps.measure":
            truth, cal = orientation_body("bench", 40, case["t"])
            job = _post(c, cal)
            assert execute_job(job, "bench-setup") == "succeeded"
            body = wmps_measure_body("bench", truth, case["r"])
        elif kind == "wmps.orientation":
            _truth, body = orientation_body("bench", case["r"], case["t"],
                                            scans=case.get("scans", 0),
                                            gross=case.get("gross", 0))
        elif kind == "multilateration.plan":
            body = plan_body("bench", case["targets"], case["grid"], case["alternatives"],
                             case.get("n", 4))
        else:
            body = selfcal_body("bench", case["m"], case["n"], trials=case.get("trials", 0),
                                gross=case.get("gross", 0), robust=case.get("robust", "none"),
                                reject=case.get("reject", True),
                                absolute=case.get("absolute", False),
                                nominal=case.get("nominal", True),
                                iterations=case.get("iterations", 100))
        raw = json.dumps(body).encode()
        t0 = time.perf_counter()
        job = _post(c, body)
        upload_s = time.perf_counter() - t0
    from pydantic import TypeAdapter

    from schemas.sessions import SessionUpload

    up = TypeAdapter(SessionUpload).validate_json(raw)
    return {"job": job, "upload_s": upload_s, "bytes": len(raw),
            "work": B.work_of(up.kind, up.data)}


def child_run(job: str) -> dict:
    import service.usecases.compute  # noqa: F401  (the imports a worker holds already)
    from service.usecases.jobs import execute_job

    before = resource.getrusage(resource.RUSAGE_SELF)
    base = before.ru_maxrss / 1024
    t0 = time.perf_counter()
    status = execute_job(job, "bench")
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF)
    peak = after.ru_maxrss / 1024
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    err = None
    if status != "succeeded":
        from service.db.engine import unit_of_work
        from service.db.models import Job

        with unit_of_work() as db:
            err = db.get(Job, job).error
    return {"status": status, "wall_s": wall, "cpu_s": cpu, "peak_mb": peak, "base_mb": base,
            "error": err}


def run_case(case: dict, timeout: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="lvmcal-budget-") as tmp:
        env = {**os.environ, "LVMCAL_DATA_DIR": tmp, "LVMCAL_REPORTS_PDF": "false"}
        for k in ("LVMCAL_DATABASE_URL", "LVMCAL_BROKER_URL"):
            env.pop(k, None)
        me = [sys.executable, str(Path(__file__).resolve())]
        if not case.get("limit"):
            env["LVMCAL_BENCH_LIFT_LIMITS"] = "1"
        s = subprocess.run([*me, "--child-setup", json.dumps(case)], env=env, cwd=ROOT,
                           capture_output=True, text=True, timeout=900)
        if s.returncode != 0:
            return {**case, "status": "setup failed", "error": (s.stderr or s.stdout)[-800:]}
        setup = json.loads(s.stdout.strip().splitlines()[-1])
        try:
            r = subprocess.run([*me, "--child-run", setup["job"]], env=env, cwd=ROOT,
                               capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {**case, **setup, "status": f"killed after {timeout:g} s",
                    "wall_s": float("inf"), "peak_mb": float("nan")}
        if r.returncode != 0:
            return {**case, **setup, "status": f"crashed ({r.returncode})",
                    "error": r.stderr[-800:], "wall_s": float("nan"), "peak_mb": float("nan")}
        return {**case, **setup, **json.loads(r.stdout.strip().splitlines()[-1])}


# --------------------------------------------------------------------------- the cases
def cases(quick: bool) -> dict[str, list[dict]]:
    """Cases per kind; ``limit: True`` marks the largest accepted uploads (worst content)."""
    K = B.LIMITS
    sc = "multilateration.selfcal"
    if quick:
        return {
            "selfcal": [{"kind": sc, "m": 200, "n": 4}, {"kind": sc, "m": 400, "n": 8,
                                                          "trials": 100, "gross": 4}],
            "measure": [{"kind": "multilateration.measure", "m": 2000, "n": 4}],
            "plan": [{"kind": "multilateration.plan", "targets": 50, "grid": 2000,
                      "alternatives": 1}],
            "orientation": [{"kind": "wmps.orientation", "r": 60, "t": 4}],
            "wmps_measure": [{"kind": "wmps.measure", "r": 2000, "t": 4}],
        }
    sel = K[sc]
    m4 = sel.max_joint_targets  # every target of a 4-station network has redundancy 1
    big8 = sel.max_readings // 8
    out = {
        "selfcal": [
            # clean data, 4..8 stations (false alarms of data snooping at alpha 0.001)
            *[{"kind": sc, "m": m, "n": 4} for m in (100, 200, 400, m4)],
            *[{"kind": sc, "m": m, "n": n} for n in (5, 6, 8)
              for m in (500, 1000, 2000, sel.max_readings // n)],
            # gross errors: snooping removes them one by one, each a re-solve
            *[{"kind": sc, "m": m, "n": 8, "gross": g} for m, g in
              ((1000, 100), (2000, 200), (big8, big8 * 8 // 100))],
            {"kind": sc, "m": big8, "n": 8, "gross": big8 * 8 // 20, "robust": "huber"},
            # 4 stations: joint target-set tests (local redundancy 1) with masking errors
            *[{"kind": sc, "m": m, "n": 4, "gross": g} for m, g in
              ((100, 3), (200, 3), (m4 // 2, 3), (m4, 2), (m4, 3), (m4, 6))],
            # Monte Carlo
            *[{"kind": sc, "m": m, "n": 8, "trials": t} for m, t in
              ((200, 1000), (1000, 1000), (1000, 5000))],
            {"kind": sc, "m": sel.max_trial_readings // (8 * 2000), "n": 8, "trials": 2000},
            # the limits: largest accepted sessions with the worst content found
            {"kind": sc, "m": big8, "n": 8, "gross": big8 * 8 // 10, "limit": True},
            {"kind": sc, "m": sel.max_readings // 5, "n": 5,
             "gross": sel.max_readings // 10, "limit": True},
            {"kind": sc, "m": m4, "n": 4, "gross": 4, "limit": True},
            {"kind": sc, "m": sel.max_trial_readings // (8 * 20_000), "n": 8,
             "trials": 20_000, "limit": True},
            {"kind": sc, "m": sel.max_readings // 8, "n": 8,
             "trials": sel.max_trial_readings // sel.max_readings, "gross": 40,
             "limit": True},
        ],
        "measure": [
            *[{"kind": "multilateration.measure", "m": m, "n": 8}
              for m in (10_000, 100_000, 300_000)],
            {"kind": "multilateration.measure", "m": 200_000, "n": 4},
            {"kind": "multilateration.measure",
             "m": K["multilateration.measure"].max_readings // 8, "n": 8, "limit": True},
        ],
        "plan": [
            *[{"kind": "multilateration.plan", "targets": 100, "grid": g, "alternatives": 0}
              for g in (10_000, 100_000, 500_000)],
            {"kind": "multilateration.plan", "targets": 2000, "grid": 1000, "alternatives": 4},
            {"kind": "multilateration.plan", "targets": 100, "grid": 100_000,
             "alternatives": 8},
            {"kind": "multilateration.plan", "targets": K["multilateration.plan"].max_targets,
             "grid": 1000, "alternatives": 0, "limit": True},
            {"kind": "multilateration.plan", "targets": 100, "alternatives": 16,
             "grid": K["multilateration.plan"].max_grid_points // 17, "limit": True},
        ],
        "orientation": [
            *[{"kind": "wmps.orientation", "r": r, "t": t} for r, t in
              ((200, 4), (1000, 4), (4000, 4), (1000, 8), (2000, 8))],
            {"kind": "wmps.orientation", "r": 200, "t": 4, "scans": 50},
            {"kind": "wmps.orientation",
             "r": K["wmps.orientation"].max_readings // (2 * 8), "t": 8, "limit": True},
        ],
        "wmps_measure": [
            *[{"kind": "wmps.measure", "r": r, "t": 4} for r in (10_000, 100_000)],
            {"kind": "wmps.measure", "r": 50_000, "t": 8},
            {"kind": "wmps.measure", "r": K["wmps.measure"].max_readings // (2 * 8), "t": 8,
             "limit": True},
        ],
    }
    return out


# --------------------------------------------------------------------------- report
def _fit(rows: list[dict]) -> tuple[float, float] | None:
    pts = [(r["work"]["work"], r["cpu_s"]) for r in rows
           if r.get("status") == "succeeded" and r.get("work")]
    if len(pts) < 2:
        return None
    w, s = np.array(pts).T
    A = np.stack([np.ones_like(w), w], 1)
    (a, b), *_ = np.linalg.lstsq(A, s, rcond=None)
    return float(a), float(b)


def _label(c: dict) -> str:
    skip = {"kind", "limit"}
    return " ".join(f"{k}={v}" for k, v in c.items() if k not in skip)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kinds", default="selfcal,measure,plan,orientation,wmps_measure")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--limits", action="store_true", help="only the cases at the limits")
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--case", action="append", help="run only this case (JSON), repeatable")
    ap.add_argument("--child-setup")
    ap.add_argument("--child-run")
    args = ap.parse_args(argv)
    if os.environ.get("LVMCAL_BENCH_LIFT_LIMITS") and (args.child_setup or args.child_run):
        _lift_limits()
    if args.child_setup:
        print(json.dumps(child_setup(json.loads(args.child_setup))))
        return 0
    if args.child_run:
        print(json.dumps(child_run(args.child_run)))
        return 0

    load = os.getloadavg()
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, numpy {np.__version__}, "
          f"load {load[0]:.1f}; targets: limit cases <= {TARGET_S:g} s and "
          f"<= {TARGET_MB:g} MB peak")
    ok = True
    everything = ({"cases": [json.loads(c) for c in args.case]} if args.case
                  else cases(args.quick))
    if args.case:
        args.kinds = "cases"
    for group in args.kinds.split(","):
        rows = []
        print(f"\n== {group}")
        print(f"{'case':58s} {'work':>11s} {'upload':>7s} {'job s':>8s} {'cpu s':>8s} "
              f"{'peak MB':>8s}  status")
        for case in everything[group]:
            if args.limits and not case.get("limit"):
                continue
            r = run_case(case, args.timeout)
            rows.append(r)
            tag = " [limit]" if case.get("limit") else ""
            err = r.get("error")
            why = err.get("reason") if isinstance(err, dict) else err
            main_work = (r.get("work") or {}).get("work", float("nan"))
            print(f"{_label(case) + tag:58s} {main_work:11.4g} "
                  f"{r.get('upload_s', float('nan')):7.2f} {r.get('wall_s', float('nan')):8.2f} "
                  f"{r.get('cpu_s', float('nan')):8.2f} "
                  f"{r.get('peak_mb', float('nan')):8.0f}  {r['status']}"
                  + (f" ({why})" if err and r["status"] != "succeeded" else ""), flush=True)
            if case.get("limit"):
                met = (r.get("wall_s", np.inf) <= TARGET_S
                       and r.get("peak_mb", np.inf) <= TARGET_MB)
                ok &= bool(met)
        fit = _fit(rows)
        if fit:
            a, b = fit
            print(f"fit: seconds ~ {a:.3g} + {b:.4g} x work")
    print(f"\ntargets: {'met' if ok else 'NOT met'} (limit cases <= {TARGET_S:g} s, "
          f"<= {TARGET_MB:g} MB)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
