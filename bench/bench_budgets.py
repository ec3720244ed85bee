"""Work budgets per job kind: time and peak memory of one job over session sizes.

Run (from the repository root):

    .venv/bin/python bench/bench_budgets.py                 # every kind, ~20-40 min
    .venv/bin/python bench/bench_budgets.py --kinds selfcal  # one kind
    .venv/bin/python bench/bench_budgets.py --limits         # only the cases at the limits
    .venv/bin/python bench/bench_budgets.py --quick          # smoke run, small sizes
    .venv/bin/python bench/bench_budgets.py --case '{"kind": "wmps.orientation", "r": 500, "t": 4}'

Each case is one job as the service runs it: a fresh SQLite database in a temporary
directory, the session uploaded through the API (``TestClient``: the same validation, so a
case at the limits must be accepted by them), then ``service.usecases.jobs.execute_job`` in
a *fresh* process (parse the stored body, the kind's runner with the options the service
uses - data snooping, Monte Carlo, restarts -, the JSON QA report, storing the result).
Measured per case: wall and CPU time of ``execute_job`` and the peak resident memory of
that process (``ru_maxrss``; it holds the imports a worker holds). Cases above
``--timeout`` seconds are killed and reported as such. Cases not marked ``limit`` run with
every limit of :mod:`schemas.budgets` raised 1000-fold, to measure beyond them.

The script prints the cases with their work figure (:func:`schemas.budgets.work_of`: the
count the kind's budget is stated in), a power-law fit ``cpu s ~ c * work^p`` per content
class, and the limit check: the cases at the limits (the largest accepted uploads, with the
worst content found) must take at most ``TARGET_S`` = job_time_limit_s / 10 = 60 s of CPU
(the wall time on an idle core; the machine these ran on is shared, so wall time is printed
but not judged) with a peak below ``TARGET_MB``. Exit code 0 when every limit case meets
both.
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
    """Cases per kind: how the cost grows, and (``limit``) the largest uploads the limits
    accept, with the worst content found (run with the real limits: they must be
    accepted). ``class`` groups cases of one content for the fit."""
    K = B.LIMITS
    sc, ms, pl = "multilateration.selfcal", "multilateration.measure", "multilateration.plan"
    wo, wm = "wmps.orientation", "wmps.measure"
    if quick:
        return {
            "selfcal": [{"kind": sc, "m": 100, "n": 4, "class": "clean"},
                        {"kind": sc, "m": 200, "n": 8, "trials": 100, "gross": 4,
                         "class": "gross"}],
            "measure": [{"kind": ms, "m": 2000, "n": 4}],
            "plan": [{"kind": pl, "targets": 50, "grid": 2000, "alternatives": 1}],
            "orientation": [{"kind": wo, "r": 60, "t": 4}],
            "wmps_measure": [{"kind": wm, "r": 2000, "t": 4}],
        }
    sel, mea, pla = K[sc], K[ms], K[pl]
    ori, wme = K[wo], K[wm]
    m8 = sel.max_readings // 8  # the most targets of an 8-station network
    w8 = sel.max_readings_without_nominal // 8  # the same without nominal stations
    joint = sel.max_joint_targets
    return {
        "selfcal": [
            *[{"kind": sc, "m": m, "n": 8, "class": "clean"} for m in (m8 // 4, m8 // 2, m8)],
            *[{"kind": sc, "m": m, "n": 8, "gross": m * 8 // 20, "class": "gross 5 %"}
              for m in (m8 // 4, m8 // 2, m8)],
            *[{"kind": sc, "m": m, "n": 8, "gross": m * 8 // 10, "class": "gross 10 %"}
              for m in (m8 // 4, m8 // 2)],
            *[{"kind": sc, "m": m, "n": 8, "nominal": False, "class": "no nominal"}
              for m in (w8 // 2, w8, m8)],
            *[{"kind": sc, "m": m, "n": 8, "nominal": False, "gross": m * 8 // 10,
               "class": "no nominal, gross 10 %"} for m in (w8 // 2, m8)],
            {"kind": sc, "m": m8, "n": 8, "gross": m8 * 8 // 20, "robust": "huber",
             "class": "huber"},
            *[{"kind": sc, "m": m, "n": 4, "gross": 3, "class": "joint"}
              for m in (joint // 3, 2 * joint // 3)],
            *[{"kind": sc, "m": m8, "n": 8, "trials": t, "class": "monte carlo"}
              for t in (100, 400)],
            # the limits: the most readings with 10 % gross errors (no start explains
            # them), with and without nominal stations, the most jointly tested targets (4
            # and 5 stations, masking errors), the most Monte Carlo trial readings, 4
            # stations without data snooping
            {"kind": sc, "m": m8, "n": 8, "gross": m8 * 8 // 10, "limit": True},
            {"kind": sc, "m": w8, "n": 8, "gross": w8 * 8 // 10, "nominal": False,
             "limit": True},
            {"kind": sc, "m": joint, "n": 4, "gross": 10, "limit": True},
            {"kind": sc, "m": joint * 2, "n": 5, "gross": joint, "limit": True},
            {"kind": sc, "m": m8, "n": 8, "trials": sel.max_trial_readings // (8 * m8),
             "gross": 40, "limit": True},
            {"kind": sc, "m": sel.max_readings // 4, "n": 4, "reject": False, "gross": 100,
             "limit": True},
        ],
        "measure": [
            *[{"kind": ms, "m": m, "n": 8} for m in (10_000, 50_000)],
            {"kind": ms, "m": min(mea.max_points, mea.max_readings // 8), "n": 8,
             "limit": True},
        ],
        "plan": [
            *[{"kind": pl, "targets": 100, "grid": g, "alternatives": 0}
              for g in (10_000, 100_000)],
            {"kind": pl, "targets": 100, "grid": pla.max_grid_points, "alternatives": 0,
             "limit": True},
            {"kind": pl, "targets": 100, "grid": pla.max_grid_points // 17,
             "alternatives": 16, "limit": True},
            {"kind": pl, "targets": pla.max_targets, "grid": 1331, "alternatives": 16,
             "limit": True},
        ],
        "orientation": [
            *[{"kind": wo, "r": r, "t": 4, "class": "clean"} for r in (100, 250, 500)],
            *[{"kind": wo, "r": r, "t": 4, "gross": r * 8 // 10, "class": "gross 10 %"}
              for r in (100, 250, 500)],
            {"kind": wo, "r": 100, "t": 4, "scans": 50, "class": "scans"},
            {"kind": wo, "r": ori.max_readings // 8, "t": 4,
             "gross": ori.max_readings // 10, "limit": True},
            {"kind": wo, "r": ori.max_readings // 16, "t": 8,
             "gross": ori.max_readings // 10, "limit": True},
        ],
        "wmps_measure": [
            *[{"kind": wm, "r": r, "t": 4} for r in (5_000, 15_000)],
            {"kind": wm, "r": min(wme.max_receivers, wme.max_readings // 8), "t": 4,
             "limit": True},
            {"kind": wm, "r": wme.max_readings // 16, "t": 8, "limit": True},
        ],
    }


# --------------------------------------------------------------------------- report
def _fit(rows: list[dict]) -> list[str]:
    """Per content class: cpu seconds ~ c * work^p (least squares in log-log)."""
    out = []
    classes: dict[str, list[tuple[float, float]]] = {}
    for r in rows:
        if r.get("status") in ("succeeded", "failed") and r.get("work") and \
                r.get("cpu_s", 0) > 0 and not r.get("limit"):
            classes.setdefault(r.get("class", "all"), []).append((r["work"]["work"],
                                                                  r["cpu_s"]))
    for name, pts in classes.items():
        if len({w for w, _ in pts}) < 2:
            continue
        w, t = np.log(np.array(pts)).T
        p, logc = np.polyfit(w, t, 1)
        out.append(f"fit [{name}]: cpu s ~ {np.exp(logc):.3g} x work^{p:.2f}")
    return out


def _label(c: dict) -> str:
    skip = {"kind", "limit", "class"}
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
          f"load {load[0]:.1f}; targets: limit cases <= {TARGET_S:g} s of CPU and "
          f"<= {TARGET_MB:g} MB peak (wall time is printed too: it grows with the load)")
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
            why = err.get("reason") if isinstance(err, dict) else str(err)[-300:]
            main_work = (r.get("work") or {}).get("work", float("nan"))
            print(f"{_label(case) + tag:58s} {main_work:11.4g} "
                  f"{r.get('upload_s', float('nan')):7.2f} {r.get('wall_s', float('nan')):8.2f} "
                  f"{r.get('cpu_s', float('nan')):8.2f} "
                  f"{r.get('peak_mb', float('nan')):8.0f}  {r['status']}"
                  + (f" ({why})" if err and r["status"] != "succeeded" else ""), flush=True)
            if case.get("limit"):
                met = (r.get("cpu_s", np.inf) <= TARGET_S
                       and r.get("peak_mb", np.inf) <= TARGET_MB)
                ok &= bool(met)
        for line in _fit(rows):
            print(line)
    print(f"\ntargets: {'met' if ok else 'NOT met'} (limit cases <= {TARGET_S:g} s of CPU, "
          f"<= {TARGET_MB:g} MB; load now {os.getloadavg()[0]:.1f})")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
