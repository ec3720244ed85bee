"""The benchmark scripts keep running (smoke runs at small sizes).

Timings are not asserted here (they live in bench/README.md); what is asserted is that the
scripts run to their summary, print every case and that their built-in agreement checks
(baseline vs engine parameters and sigmas) hold. Exit status 0 or 1 (targets met or not)
is accepted: at smoke sizes the ratios are dominated by start-up costs.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def test_multilateration_bench_quick_run():
    out = _run("bench/bench_multilateration.py", "--quick")
    assert out.returncode in (0, 1), out.stderr
    for case in ("[1] 4x20 calibration, straightforward", "[1] 4x20 calibration, tuned",
                 "[2] 100 MC trials", "[3] 8 x 1000 targets", "[4] tracemalloc",
                 "[5] 100000 points", "targets (--quick"):
        assert case in out.stdout, out.stdout


def test_wmps_bench_small_run():
    out = _run("bench/bench_wmps.py", "--points", "2000", "--loop-points", "20",
               "--repeats", "1")
    assert out.returncode in (0, 1), out.stderr
    assert "status ok" in out.stdout and "TARGETS" in out.stdout, out.stdout


def test_load_bench_small_embedded_run():
    out = _run("bench/bench_load.py", "--mode", "embedded", "--uploads", "12", "--clients", "3")
    assert out.returncode == 0, out.stdout + out.stderr[-3000:]
    assert "lost 0, duplicated 0, 5xx 0" in out.stdout and "load test: clean" in out.stdout
