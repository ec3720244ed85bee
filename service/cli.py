"""``lvmcal`` command line: run the service, workers, migrations, and a small client.

    lvmcal serve            migrate, then API + embedded worker(s) on one machine
    lvmcal api              API only (distributed: behind a load balancer)
    lvmcal worker           embedded runner (polls the database; --role jobs|reports|all)
    lvmcal migrate          alembic upgrade head
    lvmcal audit-verify     verify the audit chain (links, head, checkpoints, records)
    lvmcal audit-checkpoint a signed checkpoint of the chain head (keep it off the DB host)
    lvmcal replay NETWORK   recompute every calibration version from its stored session
    lvmcal submit FILE      upload a session JSON, wait, print the result summary and the
                            QA verdict; exit 1 if refused, the job failed or its verdict is
                            FAIL, 2 if the service cannot be reached
    lvmcal keys create      make an API key (the first admin key of a deployment); list,
                            revoke (on the server: straight in the database)

The client commands find the service at --url, else $LVMCAL_URL, else the ``url`` of the
config file ($LVMCAL_CONFIG, default ~/.config/lvmcal/config.toml), else
http://127.0.0.1:8000; the API key is $LVMCAL_API_KEY (or $LVMCAL_TOKEN), else the config
file's ``key``.
"""

from __future__ import annotations

import argparse
import getpass
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Mapping
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_URL = "http://127.0.0.1:8000"


def migrate() -> None:
    from alembic import command
    from alembic.config import Config

    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.attributes["skip_logging"] = True
    logging.getLogger("alembic").setLevel(logging.WARNING)  # not "Context impl SQLiteImpl"
    command.upgrade(cfg, "head")


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """Linux: the worker gets SIGTERM when ``serve`` dies, even by SIGKILL (no orphans)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _allow_open(args) -> bool:
    return bool(getattr(args, "allow_open", False)) or os.environ.get(
        "LVMCAL_ALLOW_OPEN", "").strip().lower() in ("1", "true", "yes")


def _bind_refused(args) -> bool:
    """Print why the server must not start and return True (see service.keys)."""
    from service.db.engine import unit_of_work
    from service.keys import open_bind_refusal

    try:
        with unit_of_work() as db:
            why = open_bind_refusal(db, args.host, _allow_open(args))
    except Exception as exc:  # e.g. a database that was never migrated
        why = (f"cannot read the API keys ({type(exc).__name__}: "
               f"{' '.join(str(exc).split())[:200]}); run 'lvmcal migrate' first")
    if why:
        print(f"lvmcal {args.cmd}: {why}", file=sys.stderr)
    return why is not None


def settings_problem() -> str | None:
    """Why the service's settings cannot be used (one line), or None: every LVMCAL_*
    variable parses, the database URL parses, and the timings are consistent. Checked
    before ``serve`` / ``api`` / ``worker`` start instead of on the first request."""
    from pydantic import ValidationError
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    from service.api.routes.health import readiness_settings
    from service.audit.settings import audit_settings
    from service.settings import get_settings
    from service.webhooks.settings import webhook_settings
    from workers.heartbeat import runner_settings

    built = (get_settings, readiness_settings, webhook_settings, runner_settings)
    for cached in built:
        cached.cache_clear()  # read the environment as it is now
    prefixes = ("LVMCAL_", "LVMCAL_READY_", "LVMCAL_WEBHOOK_", "LVMCAL_RUNNER_",
                "LVMCAL_AUDIT_")
    for make, prefix in zip((*built, audit_settings), prefixes, strict=True):
        try:
            make()
        except ValidationError as exc:
            return "; ".join(
                f"{prefix}{'_'.join(map(str, e['loc'])).upper()}={e.get('input')!r}: "
                f"{e['msg']}" for e in exc.errors())
    s = get_settings()
    try:
        make_url(s.sqlalchemy_url)
    except ArgumentError as exc:
        return f"LVMCAL_DATABASE_URL cannot be parsed as a database URL ({exc})"
    for name in ("heartbeat_s", "stale_after_s", "job_time_limit_s", "poll_interval_s",
                 "reconcile_every_s", "requeue_after_s"):
        if not getattr(s, name) > 0:
            return f"LVMCAL_{name.upper()}={getattr(s, name)!r}: must be above 0"
    if s.stale_after_s <= s.heartbeat_s:
        return (f"LVMCAL_STALE_AFTER_S={s.stale_after_s:g} must be above LVMCAL_HEARTBEAT_S="
                f"{s.heartbeat_s:g} (a runner beats several times before it is stale)")
    return None


def _settings_refused(args) -> bool:
    """Print why the settings cannot be used and return True (exit 2 at start-up)."""
    why = settings_problem()
    if why:
        print(f"lvmcal {args.cmd}: invalid settings: {why}", file=sys.stderr)
    return why is not None


class RunnerSupervisor:
    """Starts the runner processes of ``lvmcal serve`` and restarts one that exits, for
    whatever reason, after a back-off (``backoff[0]`` s doubling to ``backoff[1]``, back to
    the first after it stayed up ``steady_s``); stops them all on :meth:`stop`.

    A thread of its own, beside uvicorn's loop in the main thread, watches them; it also
    starts them (Linux's parent-death signal belongs to the thread that forked: the
    runners get SIGTERM when this thread ends, which is after it stopped them)."""

    def __init__(self, commands: Mapping[str, list[str]], *, backoff=(1.0, 30.0),
                 steady_s: float = 60.0, poll_s: float = 0.2, spawn=None):
        self.commands = dict(commands)
        self.backoff, self.steady_s, self.poll_s = backoff, steady_s, poll_s
        self.spawn = spawn or (lambda cmd: subprocess.Popen(cmd, preexec_fn=_die_with_parent))
        self.procs: dict[str, subprocess.Popen | None] = dict.fromkeys(self.commands)
        self.restarts: dict[str, int] = dict.fromkeys(self.commands, 0)
        self._log = logging.getLogger("service.cli.supervisor")
        self._stop = threading.Event()
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._run, name="runner-supervisor",
                                        daemon=True)

    def start(self) -> RunnerSupervisor:
        self._thread.start()
        self._started.wait(60)
        return self

    def _launch(self, name: str) -> bool:
        try:
            self.procs[name] = p = self.spawn(self.commands[name])
        except OSError:
            self._log.exception("runner %s could not be started", name)
            return False
        self._log.info("runner %s started (pid %s)", name, p.pid)
        return True

    def _run(self) -> None:
        first = self.backoff[0]
        delay = dict.fromkeys(self.commands, first)
        up_since = dict.fromkeys(self.commands, time.monotonic())
        due: dict[str, float | None] = {}
        for name in self.commands:
            due[name] = None if self._launch(name) else time.monotonic() + first
        self._started.set()
        try:
            while not self._stop.wait(self.poll_s):
                now = time.monotonic()
                for name, p in self.procs.items():
                    if due[name] is not None:
                        if now >= due[name]:
                            self.restarts[name] += 1
                            up_since[name] = now
                            due[name] = None if self._launch(name) else now + delay[name]
                        continue
                    code = p.poll()
                    if code is None:
                        continue
                    if now - up_since[name] >= self.steady_s:
                        delay[name] = first  # it had been running well: a fresh start
                    self._log.warning("runner %s (pid %s) exited with code %s; restarting in "
                                      "%g s", name, p.pid, code, delay[name])
                    due[name] = now + delay[name]
                    delay[name] = min(2 * delay[name], self.backoff[1])
        finally:
            self._terminate()

    def _terminate(self) -> None:
        running = [p for p in self.procs.values() if p is not None and p.poll() is None]
        for p in running:
            p.terminate()
        for p in running:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()

    def stop(self) -> None:
        """Stop watching, then stop every runner (SIGTERM; SIGKILL after 30 s)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


def runner_commands(workers: int, distributed: bool) -> dict[str, list[str]]:
    """name -> command of the runners ``lvmcal serve`` starts: N job runners and one more
    for the documents (HTML / PDF), so a job never waits behind a report."""
    if distributed:
        # -I workers.heartbeat: the worker's main process beats in the runners table
        celery = [sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker",
                  "-I", "workers.heartbeat", "--loglevel", "INFO", "--concurrency", "1", "-Q"]
        cmds = {f"jobs-{i + 1}": [*celery, "lvmcal", "-n", f"jobs{i + 1}.{os.getpid()}@%h"]
                for i in range(workers)}
        cmds["reports"] = [*celery, "lvmcal.reports", "-n", f"reports.{os.getpid()}@%h"]
    else:
        runner = [sys.executable, "-m", "service.cli", "worker", "--role"]
        cmds = {f"jobs-{i + 1}": [*runner, "jobs"] for i in range(workers)}
        cmds["reports"] = [*runner, "reports"]
    return cmds


def _serve(args) -> int:
    if _settings_refused(args):
        return 2
    migrate()
    if _bind_refused(args):
        return 2
    # uvicorn restores this handler and re-raises SIGTERM after its graceful shutdown:
    # turning it into SystemExit lets the finally block below stop the workers.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    supervisor = None
    if not args.no_worker:
        from service.settings import get_settings
        from workers.heartbeat import runner_settings

        rs = runner_settings()
        supervisor = RunnerSupervisor(
            runner_commands(args.workers, get_settings().distributed),
            backoff=(rs.restart_backoff_s, rs.restart_backoff_max_s),
            steady_s=rs.steady_s).start()
    try:
        return _run_api(args)
    finally:
        if supervisor is not None:
            supervisor.stop()


def _api(args) -> int:
    if _settings_refused(args) or _bind_refused(args):
        return 2
    return _run_api(args)


def _run_api(args) -> int:
    import uvicorn

    from service.logging import uvicorn_log_config

    # our middleware writes the access line (with the request id); uvicorn's is off
    uvicorn.run("service.api.app:create_app", factory=True, host=args.host, port=args.port,
                log_config=uvicorn_log_config(), access_log=False)
    return 0


def _worker(args) -> int:
    if _settings_refused(args):
        return 2
    from workers.embedded import EmbeddedRunner

    EmbeddedRunner(role=args.role).run_forever()
    return 0


def _replay(args) -> int:
    from service.usecases.replay import replay_network

    rows = replay_network(args.network)
    print(json.dumps(rows, indent=2))
    return 0 if rows and all(r["reproduced"] and r.get("verdict_reproduced") is not False
                             for r in rows) else 1


class ConfigError(Exception):
    """The client configuration cannot be used (one line)."""


def config_path(env: Mapping[str, str] = os.environ) -> tuple[Path, bool]:
    """(path of the client config file, whether it was named explicitly)."""
    if env.get("LVMCAL_CONFIG"):
        return Path(env["LVMCAL_CONFIG"]).expanduser(), True
    base = Path(env.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return base / "lvmcal" / "config.toml", False


def client_settings(url: str | None = None, env: Mapping[str, str] = os.environ
                    ) -> tuple[str, str | None]:
    """(service URL, API key or None): --url, $LVMCAL_URL, the config file's ``url``, the
    default; $LVMCAL_API_KEY, $LVMCAL_TOKEN, the config file's ``key``."""
    path, explicit = config_path(env)
    config: dict = {}
    if explicit or path.is_file():
        try:
            config = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(f"cannot read the config file {path}: {exc.strerror}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"config file {path} is not TOML: {exc}") from None
        unknown = sorted(set(config) - {"url", "key"})
        if unknown or not all(isinstance(v, str) for v in config.values()):
            raise ConfigError(f"config file {path}: only the strings 'url' and 'key' are "
                              f"known (got {', '.join(sorted(config))})")
    url = url or env.get("LVMCAL_URL") or config.get("url") or DEFAULT_URL
    key = env.get("LVMCAL_API_KEY") or env.get("LVMCAL_TOKEN") or config.get("key")
    return url, key or None


def _submit(args) -> int:
    from service.client import LvmcalClient, ServiceUnreachable

    try:
        url, key = client_settings(args.url)
    except ConfigError as exc:
        print(f"lvmcal submit: {exc}", file=sys.stderr)
        return 2
    try:
        body = Path(args.file).read_bytes()
        tables = {}
        for name, csv in args.table or ():
            tables[name] = Path(csv).read_bytes()
    except OSError as exc:
        print(f"lvmcal submit: cannot read {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    try:
        with LvmcalClient(url, key=key, timeout=60) as api:
            return submit(api, body, timeout=args.timeout, tables=tables, rerun=args.rerun)
    except ServiceUnreachable as exc:
        print(f"lvmcal submit: {exc}; is it running (scripts/serve)? the URL is set with "
              "--url, LVMCAL_URL or the config file", file=sys.stderr)
        return 2


def submit(client, body: bytes, *, timeout: float = 300, pause=time.sleep,
           out=None, err=None, tables: Mapping[str, bytes] | None = None,
           rerun: bool = False) -> int:
    """Upload ``body`` (with CSV ``tables``: multipart), wait for its job, print the result
    summary (stdout, JSON) and the QA verdict with the failed checks (stderr). ``client``:
    an :class:`~service.client.LvmcalClient`, or an httpx-like client it wraps.

    Exit code: 0 = succeeded and PASS; 1 = upload refused (one line: the problem), job
    failed or not finished in time, QA verdict FAIL, or any other HTTP error. Raises
    :class:`~service.client.ServiceUnreachable` when no answer comes."""
    from service.client import ApiError, LvmcalClient

    out, err = out or sys.stdout, err or sys.stderr
    api = client if isinstance(client, LvmcalClient) else LvmcalClient(http=client)
    try:
        job = api.upload_session(body, tables=tables or None, rerun=rerun)["job"]
    except ApiError as exc:
        print(f"lvmcal submit: upload refused: {exc}", file=err)
        return 1
    try:
        print(f"job {job['id']} queued", file=err)
        job = api.wait_for_job(job["id"], timeout=timeout, pause=pause)
        if job["status"] in ("queued", "running"):
            print(json.dumps(job, indent=2), file=out)
            print(f"job {job['id']} still {job['status']} after {timeout:g} s", file=err)
            return 1
        if job["status"] == "succeeded":
            print(json.dumps(api.get_job_result(job["id"])["summary"], indent=2), file=out)
        else:
            print(json.dumps(job, indent=2), file=out)
        try:
            report = api.get_job_report(job["id"])
        except ApiError:
            report = None
    except ApiError as exc:
        print(f"lvmcal submit: {exc}", file=err)
        return 1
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


def _keys(args) -> int:
    """lvmcal keys create | list | revoke: straight in the database (the server's shell)."""
    from service.db.engine import unit_of_work
    from service.keys import create_key, list_keys, revoke_key
    from service.usecases.errors import UseCaseError

    migrate()
    me = _local_user()
    try:
        with unit_of_work() as db:
            if args.keys_cmd == "create":
                row, key = create_key(db, site=args.site, name=args.name, roles=args.role,
                                      created_by=me, expires_at=args.expires)
                lines = [_key_line(row)]
            elif args.keys_cmd == "list":
                key, lines = None, [_key_line(r) for r in list_keys(db, args.site)]
            else:
                key, lines = None, [_key_line(revoke_key(db, args.key_id, by=me))]
    except UseCaseError as exc:
        print(f"lvmcal keys {args.keys_cmd}: {exc.detail}", file=sys.stderr)
        return 1
    if key is not None:  # only after the commit
        print(key)
        print(f"created {lines[0]}", file=sys.stderr)
        print("store this key now: it cannot be shown again (only its SHA-256 is kept)",
              file=sys.stderr)
    elif args.keys_cmd == "revoke":
        print(f"revoked {lines[0]}")
    else:
        print("\n".join(lines) if lines else "no API keys", file=sys.stdout)
    return 0


def _local_user() -> str:
    try:
        return f"cli:{getpass.getuser()}"
    except Exception:  # no login name (some containers)
        return "cli"


def _key_line(row) -> str:
    state = ("revoked " + row.revoked_at.isoformat(timespec="seconds")) if row.revoked_at \
        else ("expires " + row.expires_at.isoformat(timespec="seconds")) if row.expires_at \
        else "no expiry"
    return (f"{row.id}  site={row.site_id}  name={row.name!r}  roles={','.join(row.roles)}  "
            f"{state}")


def _table_arg(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not (sep and name.strip() and path):
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=CSV (e.g. lengths=lengths.csv)")
    return name.strip(), path


def _iso_time(text: str) -> datetime:
    try:
        return datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an ISO 8601 time (e.g. 2027-06-30T00:00:00Z)") from None


def build_parser() -> argparse.ArgumentParser:
    from service.audit.cli import add_checkpoint_parser, add_verify_arguments

    """The ``lvmcal`` command line (also checked against docker-compose.yml by a test)."""
    p = argparse.ArgumentParser(prog="lvmcal", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("serve", "api"):
        sp = sub.add_parser(name)
        sp.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default %(default)s); a non-loopback address "
                        "needs API keys (lvmcal keys create) or --allow-open")
        sp.add_argument("--port", type=int, default=8000)
        sp.add_argument("--allow-open", action="store_true",
                        help="serve a non-loopback address in open development mode (no "
                        "keys: X-Actor / X-Roles are trusted); also LVMCAL_ALLOW_OPEN=1")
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
    add_verify_arguments(sp)  # --checkpoint FILE (repeatable)
    add_checkpoint_parser(sub)  # lvmcal audit-checkpoint [--out FILE]
    sp = sub.add_parser("replay", help="recompute every calibration version of a network")
    sp.add_argument("network")
    sp = sub.add_parser("submit", help="upload a session, wait for its job, print the "
                        "summary and the QA verdict (exit 1 on a failed job or FAIL, 2 when "
                        "the service cannot be reached)")
    sp.add_argument("file", help="the session (JSON)")
    sp.add_argument("--url", default=None,
                    help="base URL of the service (default: $LVMCAL_URL, else the config "
                    f"file's url, else {DEFAULT_URL}; scripts/serve --port changes the "
                    "port); the API key is $LVMCAL_API_KEY (or $LVMCAL_TOKEN) or the config "
                    "file's key")
    sp.add_argument("--table", action="append", metavar="NAME=CSV", type=_table_arg,
                    help="send a CSV table part (lengths, absolute, angles) with the "
                    "session: multipart/form-data (repeatable)")
    sp.add_argument("--rerun", action="store_true",
                    help="compute bytes uploaded before again (without it the service "
                    "answers 409 duplicate_session naming the earlier session)")
    sp.add_argument("--timeout", type=float, default=300,
                    help="seconds to wait for the job to finish (default %(default)s)")
    sp = sub.add_parser("keys", help="API keys: create (prints the key once), list, revoke")
    keys = sp.add_subparsers(dest="keys_cmd", required=True)
    kp = keys.add_parser("create", help="make an API key; its secret is printed only now")
    kp.add_argument("--site", required=True, help="the site whose networks the key sees")
    kp.add_argument("--name", required=True, help="the actor the key acts as")
    kp.add_argument("--role", action="append", required=True,
                    choices=("submitter", "reviewer", "auditor", "admin"),
                    help="a role of the key (repeatable)")
    kp.add_argument("--expires", type=_iso_time, metavar="ISO8601",
                    help="expiry with its UTC offset, e.g. 2027-06-30T00:00:00Z")
    kp = keys.add_parser("list", help="keys (never the keys themselves), oldest first")
    kp.add_argument("--site", help="only this site's keys")
    kp = keys.add_parser("revoke", help="revoke a key at once (idempotent)")
    kp.add_argument("key_id", help="the key's id (lvmcal keys list)")
    return p


def main(argv: list[str] | None = None) -> int:
    from service.audit import cli as audit_cli
    from service.logging import configure_logging

    args = build_parser().parse_args(argv)
    if args.cmd in ("submit", "keys", "audit-verify", "audit-checkpoint"):
        configure_logging(json=False, level="WARNING")  # a person at a terminal: problems
    else:  # servers and workers: one JSON object per line (LVMCAL_LOG_FORMAT=console)
        configure_logging()
    if args.cmd == "migrate":
        migrate()
        return 0
    return {"serve": _serve, "api": _api, "worker": _worker,
            "audit-verify": audit_cli.verify_command,
            "audit-checkpoint": audit_cli.checkpoint_command,
            "replay": _replay, "submit": _submit, "keys": _keys}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
