"""What the service benchmarks share: ``lvmcal serve`` in a subprocess with its own data
directory (and, distributed, its own PostgreSQL database and a flushed Redis db), a free
port, percentiles. Used by bench_service.py and bench_load.py."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(xs: list[float], q: float) -> float:
    """The q-th percentile of ``xs`` (NaN for none)."""
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


class Server:
    """``lvmcal serve`` (``--workers`` if given) until :meth:`stop`. ``mode`` distributed
    uses database ``db_name`` on ``pg`` (dropped and created) and ``redis_url`` (flushed);
    any other mode is embedded SQLite in the temporary data directory. ``db_url`` is the
    database it uses; the constructor returns once the API answers ready."""

    def __init__(self, mode: str, pg: str, redis_url: str, *, workers: int | None,
                 db_name: str, prefix: str = "lvmcal-bench-"):
        self.port = free_port()
        self.tmp = tempfile.TemporaryDirectory(prefix=prefix)
        env = {**os.environ, "LVMCAL_DATA_DIR": self.tmp.name}
        for k in ("LVMCAL_DATABASE_URL", "LVMCAL_BROKER_URL"):
            env.pop(k, None)
        self.db_url = f"sqlite:///{self.tmp.name}/lvmcal.sqlite3"  # settings.sqlalchemy_url
        if mode == "distributed":
            import redis
            import sqlalchemy as sa

            admin = sa.create_engine(pg + "/postgres", isolation_level="AUTOCOMMIT")
            with admin.connect() as c:
                c.execute(sa.text(f"DROP DATABASE IF EXISTS {db_name} WITH (FORCE)"))
                c.execute(sa.text(f"CREATE DATABASE {db_name}"))
            admin.dispose()
            redis.Redis.from_url(redis_url).flushdb()
            self.db_url = env["LVMCAL_DATABASE_URL"] = f"{pg}/{db_name}"
            env["LVMCAL_BROKER_URL"] = redis_url
        cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(self.port)]
        if workers:
            cmd += ["--workers", str(workers)]
        self.log_path = Path(self.tmp.name) / "serve.log"
        self.log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        self.base = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.base + "/v1/health/ready", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        tail = self.log_path.read_text(errors="replace")[-3000:]
        self.stop()
        raise RuntimeError(f"server for {mode} did not become ready:\n{tail}")

    def stop(self) -> None:
        """SIGTERM (30 s to finish), then SIGKILL the process group; remove the data."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.log.close()
        self.tmp.cleanup()
