"""QA report rendering budget: the report of a 4 x 20 self-calibration job.

Command (from the repository root):

    .venv/bin/python bench/bench_reports.py               # 5 warm repeats + 2 cold processes
    .venv/bin/python bench/bench_reports.py --repeats 2 --cold 0   # quick
    .venv/bin/python bench/bench_reports.py --no-warm-up  # a process that skipped warm_up()

Prints, per repeat, each figure's time (matplotlib -> compact SVG) and the totals of the
report's HTML (checks + figures + HTML, ``report["rendering"]``'s figures_s + html_s) and
its PDF (WeasyPrint, pdf_s); then median and max over the warm repeats, the first call of
fresh processes (with and without ``service.reports.pdf.warm_up()`` at start), the load
average, and ``targets:`` lines. Exit status 0 when every target is met, 1 otherwise.

Targets (the issue's): warm HTML < 1.5 s and PDF < 3 s (median of the repeats), and the
first call of a fresh worker process that ran ``warm_up()`` within the same targets. The
first call without warm-up is printed for reference (it pays imports and font caches).
Wall-clock times depend on the machine's load: measure when the load is moderate and
record the load average with the numbers (bench/README.md, "Reports").
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from types import SimpleNamespace

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

HTML_TARGET_S = 1.5
PDF_TARGET_S = 3.0


def selfcal_job(seed: int = 1, m: int = 20) -> tuple[SimpleNamespace, SimpleNamespace]:
    """(JobContext-like, Outcome-like) of a 4-station x ``m``-target self-calibration."""
    import numpy as np

    from metrology import multilateration as ml
    from metrology.multilateration.simulate import paper_layout, random_targets, simulate_lengths

    rng = np.random.default_rng(seed)
    stations, home = paper_layout()
    targets = random_targets(m, rng)
    lengths, _ = simulate_lengths(stations, home, targets, 0.001, rng)
    res = ml.self_calibrate(lengths, 0.001,
                            nominal=stations + rng.uniform(-100, 100, stations.shape),
                            options=ml.SelfCalOptions(reject_outliers=True))
    result = {**res.to_dict(), "station_ids": ["B1", "B2", "B3", "B4"],
              "units": {"length": "mm", "angle": "rad"}}
    ctx = SimpleNamespace(kind="multilateration.selfcal",
                          network={"id": "bench", "name": "bench", "kind": "multilateration",
                                   "tolerances": {}},
                          session={"id": "s", "sha256": "0" * 64}, job_id="bench",
                          calibration=None, upload=None)
    return ctx, SimpleNamespace(result=result, summary={})


def _timed_figures() -> dict[str, float]:
    """Time every figure drawn from now on (wraps service.reports.figures._fig)."""
    from service.reports import figures as F

    times: dict[str, float] = {}
    orig = F._fig

    def fig(pid, *a, **k):
        t = time.perf_counter()
        try:
            return orig(pid, *a, **k)
        finally:
            times[pid] = time.perf_counter() - t
    F._fig = fig
    return times


def render_once(ctx, outcome) -> dict[str, float]:
    from service.reports.render import render_job_report

    t = time.perf_counter()
    rep, arts = render_job_report(ctx, outcome, audit={"available": False}, pdf=True)
    r = rep["rendering"]
    if not r.get("pdf"):
        raise SystemExit(f"PDF not rendered: {r}")
    notes = [n for n in rep["notes"] if "could not be drawn" in n]
    if notes:
        raise SystemExit(f"figures failed: {notes}")
    return {"html": r["figures_s"] + r["html_s"], "pdf": r["pdf_s"],
            "total": time.perf_counter() - t,
            "html_kb": len(arts[0][2]) / 1024, "pdf_kb": len(arts[1][2]) / 1024}


def _warm_up():
    """service.reports.pdf.warm_up, or None in checkouts older than it (for 'before' runs)."""
    from service.reports import pdf

    return getattr(pdf, "warm_up", None)


def child(warm: bool) -> None:
    """A fresh process: (optional warm-up), then the first report; prints JSON."""
    t0 = time.perf_counter()
    ctx, outcome = selfcal_job()
    t_job = time.perf_counter()
    warm_s = None
    if warm and _warm_up() is not None:
        _warm_up()(pdf=True)
        warm_s = time.perf_counter() - t_job
    t = time.perf_counter()
    r = render_once(ctx, outcome)
    print(json.dumps({**r, "warm_up_s": warm_s, "first_call_s": time.perf_counter() - t,
                      "job_s": t_job - t0}))


def _cold(warm: bool) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", "warm" if warm else "cold"],
                         capture_output=True, text=True, timeout=600)
    if out.returncode:
        raise SystemExit(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="warm repeats (default 5)")
    ap.add_argument("--cold", type=int, default=2,
                    help="fresh processes per variant (with / without warm-up; default 2)")
    ap.add_argument("--no-warm-up", action="store_true",
                    help="warm repeats without warm_up() (no gc.freeze) at the start")
    ap.add_argument("--child", choices=("cold", "warm"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child == "warm")
        return 0

    load0 = os.getloadavg()
    print(f"load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} "
          f"({os.cpu_count()} CPUs)")
    ctx, outcome = selfcal_job()
    if args.no_warm_up:
        print("(no warm_up() in this process: --no-warm-up)")
    elif _warm_up() is not None:
        _warm_up()(pdf=True)
    else:
        print("(this checkout has no service.reports.pdf.warm_up)")
    render_once(ctx, outcome)  # the first call of this process is not a warm repeat
    figs = _timed_figures()
    runs, per_fig = [], {}
    for i in range(args.repeats):
        r = render_once(ctx, outcome)
        runs.append(r)
        for k, v in figs.items():
            per_fig.setdefault(k, []).append(v)
        print(f"repeat {i + 1}: HTML {r['html']:.3f} s  PDF {r['pdf']:.3f} s  "
              f"(figures: " + ", ".join(f"{k} {v:.3f}" for k, v in figs.items()) + ")")
    print(f"sizes: HTML {runs[-1]['html_kb']:.0f} KiB, PDF {runs[-1]['pdf_kb']:.0f} KiB")
    print("per figure (s)          median     max")
    for k, v in per_fig.items():
        print(f"  {k:20s} {statistics.median(v):8.3f} {max(v):8.3f}")
    med = {k: statistics.median(r[k] for r in runs) for k in ("html", "pdf", "total")}
    mx = {k: max(r[k] for r in runs) for k in ("html", "pdf", "total")}
    for k in ("html", "pdf", "total"):
        print(f"  {k.upper():20s} {med[k]:8.3f} {mx[k]:8.3f}")

    cold = {"warm": [_cold(True) for _ in range(args.cold)],
            "cold": [_cold(False) for _ in range(args.cold)]}
    for variant, rs in cold.items():
        for r in rs:
            extra = (f", warm_up() {r['warm_up_s']:.3f} s before" if r["warm_up_s"]
                     else " (imports, font caches)")
            print(f"fresh process, first call, {variant:4s}: HTML {r['html']:.3f} s  "
                  f"PDF {r['pdf']:.3f} s{extra}")
    load1 = os.getloadavg()
    print(f"load average at end: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")

    first_html = max((r["html"] for r in cold["warm"]), default=0.0)
    first_pdf = max((r["pdf"] for r in cold["warm"]), default=0.0)
    checks = [
        ("warm HTML (figures + HTML), median", med["html"], HTML_TARGET_S),
        ("warm PDF, median", med["pdf"], PDF_TARGET_S),
    ]
    if cold["warm"]:
        checks += [("first call after warm_up(), HTML, max", first_html, HTML_TARGET_S),
                   ("first call after warm_up(), PDF, max", first_pdf, PDF_TARGET_S)]
    ok = True
    print("targets:")
    for name, value, target in checks:
        met = value < target
        ok &= met
        print(f"  {name}: {value:.3f} s < {target} s: {'met' if met else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
