"""``lvmcal`` command line: run the service, workers, migrations, and a small client.

    lvmcal serve            migrate, then API + embedded worker(s) on one machine
    lvmcal api              API only (distributed: behind a load balancer)
    lvmcal worker           embedded runner (polls the database; --role jobs|reports|all)
    lvmcal migrate          alembic upgrade head
    lvmcal audit-verify     verify the audit hash chain, print its head
    lvmcal replay NETWORK   recompute every calibration version from its stored session
    lvmcal submit FILE      upload a session JSON, wait, print the result summary and the
                            QA verdict; exit 1 if the job failed or its verdict is FAIL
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

        # N job runners and one more for the documents (HTML / PDF), so a job never waits
        # behind a report
        if get_settings().distributed:
            celery = [sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker",
                      "--loglevel", "INFO", "--concurrency", "1", "-Q"]
            jobs_cmds = [[*celery, "lvmcal", "-n", f"jobs{i + 1}.{os.getpid()}@%h"]
                         for i in range(args.workers)]
            reports_cmd = [*celery, "lvmcal.reports", "-n", f"reports.{os.getpid()}@%h"]
        else:
            runner = [sys.executable, "-m", "service.cli", "worker", "--role"]
            jobs_cmds = [[*runner, "jobs"]] * args.workers
            reports_cmd = [*runner, "reports"]
        workers = [subprocess.Popen(cmd, preexec_fn=_die_with_parent)
                   for cmd in [*jobs_cmds, reports_cmd]]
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


def _worker(args) -> int:
    from workers.embedded import EmbeddedRunner

    EmbeddedRunner(role=args.role).run_forever()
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
    return 0 if rows and all(r["reproduced"] and r.get("verdict_reproduced") is not False
                             for r in rows) else 1


def _submit(args) -> int:
    import httpx

    headers = {"Content-Type": "application/json"}
    if token := os.environ.get("LVMCAL_TOKEN"):
        headers["Authorization"] = f"Bearer {token}"
    try:
        body = Path(args.file).read_bytes()
    except OSError as exc:
        print(f"lvmcal submit: cannot read {args.file}: {exc.strerror}", file=sys.stderr)
        return 2
    try:
        with httpx.Client(base_url=args.url, headers=headers, timeout=60) as client:
            return submit(client, body, timeout=args.timeout)
    except httpx.HTTPError as exc:
        print(f"lvmcal submit: cannot reach the service at {args.url} ({exc.__class__.__name__}:"
              f" {exc}); is it running (scripts/serve)? the port is set with --url",
              file=sys.stderr)
        return 2


def submit(client, body: bytes, *, timeout: float = 300, pause=time.sleep,
           out=None, err=None) -> int:
    """Upload ``body``, wait for its job, print the result summary (stdout, JSON) and the QA
    verdict with the failed checks (stderr). Exit code: 0 = succeeded and PASS; 1 = upload
    refused, job failed or not finished in time, or QA verdict FAIL."""
    out, err = out or sys.stdout, err or sys.stderr
    r = client.post("/v1/sessions", content=body, headers={"Content-Type": "application/json"})
    if r.status_code >= 400:
        print(json.dumps(r.json(), indent=2), file=err)
        return 1
    job = r.json()["job"]
    print(f"job {job['id']} queued", file=err)
    deadline = time.monotonic() + timeout
    while job["status"] in ("queued", "running") and time.monotonic() < deadline:
        pause(0.5)
        job = client.get(f"/v1/jobs/{job['id']}").json()
    if job["status"] in ("queued", "running"):
        print(json.dumps(job, indent=2), file=out)
        print(f"job {job['id']} still {job['status']} after {timeout:g} s", file=err)
        return 1
    if job["status"] == "succeeded":
        res = client.get(f"/v1/jobs/{job['id']}/result").json()
        print(json.dumps(res["summary"], indent=2), file=out)
    else:
        print(json.dumps(job, indent=2), file=out)
    rep = client.get(f"/v1/jobs/{job['id']}/report.json")
    report = rep.json() if rep.status_code == 200 else None
    status = (report or {}).get("verdict", {}).get("status") or job.get("qa_verdict")
    _print_verdict(job, report, err)
    return 0 if job["status"] == "succeeded" and status == "pass" else 1


def _print_verdict(job: dict, report: dict | None, err) -> None:
    if job["status"] == "failed":
        e = job.get("error") or {}
        print(f"job {job['id']} FAILED: {e.get('reason')}: {e.get('message')}", file=err)
    if report is None:
        print("verdict: unknown (no QA report)", file=err)
    else:
        v = report["verdict"]
        print(f"verdict: {v['status'].upper()} -- {v['text']}", file=err)
        for c in report.get("checks", []):
            if c.get("status") == "fail":
                print(f"  failed {c['id']}: {c.get('reason') or c.get('title')}", file=err)
    cv = job.get("created_version")
    if cv:
        note = "" if cv.get("qa_verdict") == "pass" else \
            "; approving or activating it needs an override with a written reason"
        print(f"calibration version {cv['number']} created (candidate, QA "
              f"{(cv.get('qa_verdict') or 'not recorded').upper()}){note}: {cv['href']}",
              file=err)
    print(f"report: /v1/jobs/{job['id']}/report.html", file=err)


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
    sp = sub.add_parser("worker", help="embedded runner (polls the database)")
    sp.add_argument("--role", choices=("all", "jobs", "reports"), default="all",
                    help="jobs only, documents (HTML / PDF reports) only, or both (jobs "
                    "first; default); lvmcal serve starts N job runners and one for reports")
    sub.add_parser("migrate")
    sp = sub.add_parser("audit-verify")
    sp.add_argument("--versions", action="store_true",
                    help="also re-hash every calibration version's content and covariance")
    sp = sub.add_parser("replay", help="recompute every calibration version of a network")
    sp.add_argument("network")
    sp = sub.add_parser("submit", help="upload a session, wait for its job, print the "
                        "summary and the QA verdict (exit 1 on a failed job or FAIL, 2 when "
                        "the service cannot be reached)")
    sp.add_argument("file", help="the session (JSON)")
    sp.add_argument("--url", default="http://127.0.0.1:8000",
                    help="base URL of the service (default %(default)s; scripts/serve "
                    "--port changes the port); LVMCAL_TOKEN is sent as a bearer token")
    sp.add_argument("--timeout", type=float, default=300,
                    help="seconds to wait for the job to finish (default %(default)s)")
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
