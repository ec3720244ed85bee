"""The service's processes run single-threaded BLAS unless told otherwise (service/__init__)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROBE = ("import sys, os; import workers.celery_app; "
         "print(os.environ.get('OPENBLAS_NUM_THREADS'), 'numpy' in sys.modules)")


def _probe(**env: str) -> list[str]:
    clean = {k: v for k, v in os.environ.items()
             if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                          "LVMCAL_BLAS_THREADS")}
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, env={**clean, **env},
                         capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.split()


def test_worker_import_sets_one_blas_thread_before_numpy_loads():
    threads, numpy_loaded = _probe()
    assert threads == "1"
    # the Celery app module itself does not load numpy: the engines load it later, after
    # the thread count is in the environment
    assert numpy_loaded == "False"


def test_blas_threads_setting_and_explicit_override():
    assert _probe(LVMCAL_BLAS_THREADS="2")[0] == "2"
    assert _probe(LVMCAL_BLAS_THREADS="2", OPENBLAS_NUM_THREADS="3")[0] == "3"
