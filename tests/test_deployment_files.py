"""docker-compose.yml cannot run here (no Docker engine): check it is what the tests run."""

from __future__ import annotations

import shlex
from pathlib import Path

import yaml

from service.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _command(service: str) -> list[str]:
    cmd = COMPOSE["services"][service]["command"]
    return shlex.split(cmd) if isinstance(cmd, str) else list(cmd)


def test_services_and_health_checks():
    services = COMPOSE["services"]
    assert set(services) == {"api", "worker", "postgres", "redis", "migrate"}
    for name in ("api", "worker", "postgres", "redis"):
        assert "healthcheck" in services[name], name
    redis = " ".join(_command("redis"))
    assert "--appendonly yes" in redis and "--maxmemory-policy noeviction" in redis
    for name in ("api", "worker"):
        assert services[name]["depends_on"]["migrate"]["condition"] == \
            "service_completed_successfully"


def test_app_services_use_the_same_commands_and_settings_as_the_tests():
    parser = build_parser()
    for name in ("api", "migrate"):
        cmd = _command(name)
        assert cmd[0] == "lvmcal"
        parser.parse_args(cmd[1:])  # a real subcommand with valid options
    worker = _command("worker")
    assert worker[:4] == ["celery", "-A", "workers.celery_app", "worker"]
    for name in ("api", "worker", "migrate"):
        env = COMPOSE["services"][name]["environment"]
        assert env["LVMCAL_DATABASE_URL"].startswith("postgresql+psycopg://")
        assert env["LVMCAL_BROKER_URL"].startswith("redis://")


def test_dockerfile_installs_the_lock_file():
    text = (ROOT / "Dockerfile").read_text()
    assert "requirements.lock" in text and "FROM python:3.11" in text


def test_compose_workers_consume_every_queue_the_tasks_are_sent_to():
    from workers.celery_app import JOBS_QUEUE, REPORTS_QUEUE, get_celery

    routes = get_celery().conf.task_routes
    sent_to = {JOBS_QUEUE} | {r["queue"] for r in routes.values()}
    assert sent_to == {JOBS_QUEUE, REPORTS_QUEUE}
    worker = _command("worker")
    consumed = set(worker[worker.index("-Q") + 1].split(",")) if "-Q" in worker else sent_to
    assert sent_to <= consumed

