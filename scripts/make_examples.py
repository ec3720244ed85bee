"""Regenerate docs/examples: one QA report (JSON, HTML, PDF) of every report type.

    .venv/bin/python scripts/make_examples.py [--out docs/examples] [--only selfcal,plan]

Data are simulated with known truth (the paper's layouts, ``metrology.*.simulate``) and run
through the real engines via the service's job runners where they exist; reports are
rendered by ``service.reports`` exactly as the worker does. No database is used, so the
audit head in the provenance reads "unavailable". Prints the render time of each report.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pydantic import TypeAdapter  # noqa: E402

from schemas.sessions import SessionUpload  # noqa: E402
from service.kinds.base import JobContext, Outcome  # noqa: E402
from service.registry.versions import qa_of_report  # noqa: E402
from service.reports import render_job_report, render_version_report  # noqa: E402
from service.reports.render import build_job_qa  # noqa: E402

AUDIT = {"available": False, "reason": "example rendered outside the service (no database)"}
NETWORK_ML = {"id": "cell-7", "name": "Wing assembly cell 7", "kind": "multilateration",
              "tolerances": {}, "instruments": []}
NETWORK_WM = {"id": "hall-2", "name": "Final assembly hall 2 (wMPS)", "kind": "wmps",
              "tolerances": {"max_parameter_sigma": 0.1, "max_pdop": 4.0}, "instruments": []}
_UPLOAD = TypeAdapter(SessionUpload)


def _rows(a: np.ndarray) -> list:
    return [[None if not np.isfinite(v) else float(v) for v in row] for row in a]


def _session(upload: dict) -> tuple[Any, dict]:
    import hashlib

    raw = json.dumps(upload).encode()
    parsed = _UPLOAD.validate_json(raw)
    sha = hashlib.sha256(raw).hexdigest()
    return parsed, {"id": "example-" + sha[:12], "sha256": sha, "operator": upload["operator"],
                    "measured_at": upload["measured_at"], "uploaded_by": "examples"}


def _meta(network: dict, kind: str) -> dict:
    return {"network_id": network["id"], "kind": kind, "measured_at": "2026-12-01T08:00:00Z",
            "operator": "J. Smith", "units": {"length": "mm", "angle": "rad"}}


def _ctx(kind: str, upload: dict, network: dict, calibration: dict | None = None
         ) -> JobContext:
    parsed, sess = _session(upload)
    return JobContext(job_id="job-" + sess["sha256"][:10], kind=kind, upload=parsed,
                      network=network, session=sess, calibration=calibration)


# --------------------------------------------------------------------------- multilateration
def selfcal(rng: np.random.Generator) -> tuple[JobContext, Outcome, dict]:
    """4 stations (the paper's Table 1 layout) x 20 targets, sigma 1 µm, one blunder."""
    from metrology.multilateration.simulate import (
        paper_layout,
        perturb,
        random_targets,
        simulate_lengths,
    )
    from service.kinds.multilateration_selfcal import run_selfcal

    S, H = paper_layout()
    T = random_targets(20, rng)
    L, _ = simulate_lengths(S, H, T, 0.001, rng)
    L[7, 2] += 0.015  # a gross error for data snooping to find
    L[11, 0] = np.nan  # a broken beam: missing, not zero
    nominal = perturb(S, 100.0, rng)
    up = {**_meta(NETWORK_ML, "multilateration.selfcal"),
          "instruments": [{"id": f"B{i + 1}", "serial": f"LTI-00{40 + i}",
                           "model": "tracking interferometer"} for i in range(4)],
          "data": {"stations": [{"id": f"B{i + 1}", "nominal": [float(v) for v in nominal[i]]}
                                for i in range(4)],
                   "lengths": _rows(L), "sigma": 0.001,
                   "options": {"reject_outliers": True, "monte_carlo_trials": 200, "seed": 7}}}
    ctx = _ctx("multilateration.selfcal", up, NETWORK_ML)
    outcome = run_selfcal(ctx)
    return ctx, outcome, {"truth_stations": S}


def version_dict(ctx: JobContext, outcome: Outcome, number: int, status: str = "candidate"
                 ) -> dict:
    """The fields a stored calibration version has (as the registry writes them)."""
    c = outcome.calibration
    # one verdict per computation: the version carries its job's QA (as store_outcome does)
    qa = qa_of_report(build_job_qa(ctx, outcome.result, audit=AUDIT))
    return {"id": f"ver-{number:04d}", "network_id": ctx.network["id"], "number": number,
            "qa": qa, "qa_verdict": qa["verdict"]["status"],
            "status": status, "kind": c.kind, "job_id": ctx.job_id,
            "parameters": c.parameters, "parameter_names": c.parameter_names,
            "covariance": np.asarray(c.covariance), "datum": c.datum,
            "variance_factor": c.variance_factor, "dof": c.dof,
            "residual_stats": c.residual_stats,
            "inputs": [{"session_id": ctx.session["id"], "sha256": ctx.session["sha256"]}],
            "solver": {"software": "lvmcal", "version": "0.1.0", **c.solver},
            "content_sha256": f"{number:064x}",
            "created_at": datetime(2026, 1 + 2 * number, 1, tzinfo=UTC).isoformat()}


def measure(rng: np.random.Generator, calib_version: dict, n_points: int = 400
            ) -> tuple[JobContext, Outcome]:
    from metrology.multilateration.simulate import exact_lengths
    from service.kinds.multilateration_measure import run_measure

    p = calib_version["parameters"]
    S, H = np.array(p["stations"]), np.array(p["home"])
    X = rng.uniform([200, 200, 700], [2800, 2800, 3300], (n_points, 3))
    L, _ = exact_lengths(S, H, X)
    L = L + rng.normal(0, 0.001, L.shape)
    L[5, 1] = np.nan
    L[17, :2] = np.nan  # unsolvable: 2 of 4 lengths missing
    refs = [{"index": i, "coordinates": [float(v) for v in X[i] + rng.normal(0, 0.004, 3)],
             "uncertainty": 0.005} for i in (0, 40, 80, 120, 160)]
    up = {**_meta(NETWORK_ML, "multilateration.measure"),
          "reference_artefacts": [{"id": "CP-set-3", "kind": "control_points",
                                   "certificate": "DKD-2026-118", "uncertainty": 0.005}],
          "data": {"calibration_version": calib_version["number"],
                   "station_ids": p["station_ids"], "lengths": _rows(L), "sigma": 0.001,
                   "point_ids": [f"P{i:04d}" for i in range(n_points)],
                   "reference_points": refs}}
    ctx = _ctx("multilateration.measure", up, NETWORK_ML,
               calibration={k: calib_version[k] for k in ("id", "number", "status", "parameters",
                                                          "parameter_names", "datum",
                                                          "variance_factor", "dof",
                                                          "covariance", "content_sha256")})
    return ctx, run_measure(ctx)


def plan(rng: np.random.Generator) -> tuple[JobContext, Outcome]:
    """The paper's nominal layout planned beside two alternatives (B4 shallower / deeper)."""
    from metrology.multilateration.simulate import paper_layout, random_targets
    from service.kinds.multilateration_plan import run_plan

    S, _ = paper_layout()
    T = random_targets(20, rng)

    def stations(X: np.ndarray, prefix: str = "B") -> list[dict]:
        return [{"id": f"{prefix}{i + 1}", "nominal": [float(v) for v in X[i]]}
                for i in range(len(X))]

    alts = [{"name": f"B4 at z = {z:.0f} mm", "stations": stations(paper_layout(z)[0])}
            for z in (-300.0, -3000.0)]
    up = {**_meta(NETWORK_ML, "multilateration.plan"),
          "data": {"layout_name": "paper nominal (z4 = -1224.7 mm)", "stations": stations(S),
                   "targets": [[float(v) for v in t] for t in T], "sigma": 0.001,
                   "volume": {"min": [0, 0, 500], "max": [3000, 3000, 3500], "step": 300},
                   "alternatives": alts}}
    ctx = _ctx("multilateration.plan", up, NETWORK_ML)
    return ctx, run_plan(ctx)


# --------------------------------------------------------------------------- output
def write(out: Path, name: str, report: dict, artifacts: list) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(report, indent=1, ensure_ascii=False) + "\n")
    for fname, _media, content in artifacts:
        ext = fname.rsplit(".", 1)[-1]
        if ext != "json":
            (out / f"{name}.{ext}").write_bytes(content)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "examples")
    ap.add_argument("--only", default="", help="comma-separated subset of report names")
    args = ap.parse_args(argv)
    only = {s for s in args.only.split(",") if s}
    rng = np.random.default_rng(20261201)
    done: dict[str, float] = {}

    def job(name: str, ctx: JobContext, outcome: Outcome) -> dict:
        t = time.perf_counter()
        report, artifacts = render_job_report(ctx, outcome, audit=AUDIT)
        done[name] = time.perf_counter() - t
        write(args.out, name, report, artifacts)
        return report

    ctx_sc, out_sc, _truth = selfcal(rng)
    if not only or "selfcal" in only:
        job("selfcal", ctx_sc, out_sc)
    v1 = version_dict(ctx_sc, out_sc, 1, status="active")
    if not only or "measurement" in only:
        job("measurement", *measure(rng, v1))
    if not only or "planning" in only:  # its own generator: the same with or without --only
        job("planning", *plan(np.random.default_rng(20261202)))
    if not only or "version" in only:
        history = [v1]
        # two later recalibrations of the same cell: station 3 settles by ~40 µm
        for number, shift in ((2, 0.0), (3, 0.04)):
            ctx2, out2, _ = selfcal(np.random.default_rng(number))
            if shift:
                out2.calibration.parameters["stations"][2][0] += shift
            history.append(version_dict(ctx2, out2, number,
                                        status="candidate" if number == 3 else "superseded"))
        t = time.perf_counter()
        report, artifacts = render_version_report(history[-1], history, network=NETWORK_ML,
                                                  audit=AUDIT)
        done["version"] = time.perf_counter() - t
        write(args.out, "version", report, artifacts)
    for wname, fn in (("wmps_orientation", wmps_orientation), ("wmps_measurement",
                                                                 wmps_measurement)):
        if not only or wname in only:
            job(wname, *fn(np.random.default_rng(5)))
    for name, secs in done.items():
        print(f"{name:18s} {secs:6.2f} s  -> {args.out}/{name}.{{json,html,pdf}}")
    return 0


def wmps_orientation(rng: np.random.Generator) -> tuple[JobContext, Outcome]:
    """4 transmitters, 12 control points + 20 free receivers, one blunder (the job runner)."""
    from service.kinds.wmps_orientation import run_orientation
    from tests.support.wmps_sessions import orientation_upload

    sc, upload = orientation_upload(NETWORK_WM["id"], rng=rng, blunder=(3, 1, 0, 2e-4))
    upload.update(_meta(NETWORK_WM, "wmps.orientation"))
    ctx = _ctx("wmps.orientation", upload, NETWORK_WM)
    outcome = run_orientation(ctx)
    _WMPS["truth"], _WMPS["calibration"] = sc.transmitters_true, outcome.calibration
    return ctx, outcome


_WMPS: dict[str, Any] = {}


def wmps_measurement(rng: np.random.Generator) -> tuple[JobContext, Outcome]:
    """60 points in 3 regions, 3 reference receivers (40 scans each), dynamic weights; 5
    points double as reference points measured by a laser tracker (u = 0.01 mm)."""
    from service.kinds.wmps_measure import run_measure
    from tests.support.wmps_sessions import measure_upload

    if "calibration" not in _WMPS:
        wmps_orientation(rng)
    truth, cal = _WMPS["truth"], _WMPS["calibration"]
    _, upload = measure_upload(NETWORK_WM["id"], truth, rng, n_points=60, reference_points=5)
    upload.update(_meta(NETWORK_WM, "wmps.measure"))
    version = {"id": "ver-w0001", "number": 1, "status": "active",
               "parameters": cal.parameters, "parameter_names": cal.parameter_names,
               "datum": cal.datum, "variance_factor": cal.variance_factor, "dof": cal.dof,
               "covariance": cal.covariance, "content_sha256": "1" * 64}
    ctx = _ctx("wmps.measure", upload, NETWORK_WM, version)
    return ctx, run_measure(ctx)


if __name__ == "__main__":
    raise SystemExit(main())
