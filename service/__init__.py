"""lvmcal service: HTTP API, persistence, job orchestration and QA reports (see README).

BLAS threads: one per process by default (``LVMCAL_BLAS_THREADS``, see
:class:`service.settings.Settings`). The engines' matrix products are medium-sized, where
OpenBLAS's own threads cost more than they bring on a shared machine (8 stations x 5,000
targets: 42-49 ms single-threaded against 56-110 ms with two threads, bench/README.md), and
the service scales by worker processes. It is applied here, when the package is first
imported, because the thread count must be in the environment before numpy loads its BLAS;
an explicit ``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` wins.
"""

import os as _os

_threads = _os.environ.get("LVMCAL_BLAS_THREADS", "1")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, _threads)
