"""``lvmcal`` command line: run the service, workers, migrations, and a small client.

    lvmcal serve            migrate, then API + embedded worker(s) on one machine
    lvmcal api              API only (distributed: behind a load balancer)
    lvmcal worker           embedded job runner (polls the database)
    lvmcal migrate          alembic upgrade head
    lvmcal audit-verify     verify the audit hash chain, print its head
    lvmcal replay NETWORK   recompute every calibration version from its stored session
    lvmcal submit FILE      upload a session JSON, wait, print the result summary
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def migrate() -> None:
    from alembic import command
    from alembic.config import Config

    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.attributes["skip_logging"] = True
    command.upgrade(cfg, "head")


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """Linux: the worker gets SIGTERM when ``serve`` dies, even by SIGKILL (no orphans)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _serve(args) -> int:
    migrate()
    # uvicorn restores this handler and re-raises SIGTERM after its graceful shutdown:
    # turning it into SystemExit lets the finally block below stop the workers.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    workers = []
    if not args.no_worker:
        from service.settings import get_settings

        cmd = [sys.executable, "-m", "service.cli", "worker"]
        if get_settings().distributed:
            cmd = [sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker",
                   "--loglevel", "INFO", "--concurrency", "1"]
        workers = [subprocess.Popen(cmd, preexec_fn=_die_with_parent)
                   for _ in range(args.workers)]
    try:
        return _api(args)
    finally:
        for w in workers:
            w.terminate()
        for w in workers:
            try:
                w.wait(timeout=30)
            except subprocess.TimeoutExpired:
                w.kill()


def _api(args) -> int:
    import uvicorn

    uvicorn.run("service.api.app:create_app", factory=True, host=args.host, port=args.port,
                log_level="info")
    return 0


def _worker(_args) -> int:
    from workers.embedded import EmbeddedRunner

    EmbeddedRunner().run_forever()
    return 0


def _audit_verify(args) -> int:
    from service.audit import verify_chain
    from service.db.engine import unit_of_work

    with unit_of_work() as db:
        res = verify_chain(db)
        out = {"valid": res.valid, "events": res.events, "head_hash": res.head_hash,
               "problems": list(res.problems)}
        if getattr(args, "versions", False):
            from service.registry.versions import verify_all_versions

            out["versions_checked"], problems = verify_all_versions(db)
            out["problems"] += problems
            out["valid"] = not out["problems"]
    print(json.dumps(out, indent=2))
    return 0 if out["valid"] else 1


def _replay(args) -> int:
    from service.usecases.replay import replay_network

    rows = replay_network(args.network)
    print(json.dumps(rows, indent=2))
    return 0 if rows and all(r["reproduced"] for r in rows) else 1


def _submit(args) -> int:
    import httpx

    headers = {"Content-Type": "application/json"}
    if token := os.environ.get("LVMCAL_TOKEN"):
        headers["Authorization"] = f"Bearer {token}"
    with httpx.Client(base_url=args.url, headers=headers, timeout=60) as client:
        r = client.post("/v1/sessions", content=Path(args.file).read_bytes())
        if r.status_code >= 400:
            print(json.dumps(r.json(), indent=2), file=sys.stderr)
            return 1
        job = r.json()["job"]
        print(f"job {job['id']} queued", file=sys.stderr)
        deadline = time.monotonic() + args.timeout
        while job["status"] in ("queued", "running") and time.monotonic() < deadline:
            time.sleep(0.5)
            job = client.get(f"/v1/jobs/{job['id']}").json()
        if job["status"] != "succeeded":
            print(json.dumps(job, indent=2))
            return 1
        res = client.get(f"/v1/jobs/{job['id']}/result").json()
        print(json.dumps(res["summary"], indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``lvmcal`` command line (also checked against docker-compose.yml by a test)."""
    p = argparse.ArgumentParser(prog="lvmcal", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("serve", "api"):
        sp = sub.add_parser(name)
        sp.add_argument("--host", default="127.0.0.1")
        sp.add_argument("--port", type=int, default=8000)
        if name == "serve":
            sp.add_argument("--workers", type=int, default=1)
            sp.add_argument("--no-worker", action="store_true")
    sub.add_parser("worker")
    sub.add_parser("migrate")
    sp = sub.add_parser("audit-verify")
    sp.add_argument("--versions", action="store_true",
                    help="also re-hash every calibration version's content and covariance")
    sp = sub.add_parser("replay", help="recompute every calibration version of a network")
    sp.add_argument("network")
    sp = sub.add_parser("submit")
    sp.add_argument("file")
    sp.add_argument("--url", default="http://127.0.0.1:8000")
    sp.add_argument("--timeout", type=float, default=300)
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    args = build_parser().parse_args(argv)
    if args.cmd == "migrate":
        migrate()
        return 0
    return {"serve": _serve, "api": _api, "worker": _worker, "audit-verify": _audit_verify,
            "replay": _replay, "submit": _submit}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
