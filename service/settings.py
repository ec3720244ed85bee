"""Service settings, read once from the environment (prefix ``LVMCAL_``).

With no settings at all the service runs *embedded*: SQLite in ``data_dir`` and a
database-polling job runner, no external server. Setting ``LVMCAL_DATABASE_URL`` to a
PostgreSQL URL and ``LVMCAL_BROKER_URL`` to a Redis URL switches to the *distributed*
deployment (Celery workers); the jobs table stays the system of record in both.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LVMCAL_", extra="ignore")

    data_dir: Path = Field(Path("var"), description="Where the embedded SQLite database lives.")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default SQLite.")
    broker_url: str | None = Field(None, description="Celery broker; unset = embedded.")

    max_body_bytes: int = Field(16 * 1024 * 1024, description="Largest accepted upload, bytes.")
    job_time_limit_s: float = Field(600.0, description="Hard time limit of one job, seconds.")
    job_max_attempts: int = Field(3, description="Attempts before a job that keeps crashing fails.")
    heartbeat_s: float = Field(2.0, description="How often a running job refreshes its heartbeat.")
    stale_after_s: float = Field(20.0, description="A running job silent this long is reclaimable.")
    requeue_after_s: float = Field(30.0, description="Re-send a job still queued this long.")
    reconcile_every_s: float = Field(5.0, description="Reconciler period, seconds.")
    republish_after_s: float | None = Field(
        None, gt=0, description="Distributed: the reconciler re-sends a queued job at most "
        "once per this many seconds (its visibility window; default the broker's "
        "visibility timeout, 2 x job_time_limit_s + 300), and at once after a broker restart.")
    publish_timeout_s: float = Field(
        1.0, gt=0, description="Distributed: connect / socket timeout of one publish to the "
        "broker (no retries; an unsent job is sent later by the reconciler).")
    max_queued_jobs: int = Field(
        5000, ge=0, description="Back-pressure: uploads answer 503 queue_full with Retry-After "
        "while this many jobs are queued (0 = no limit).")
    console_session_hours: float = Field(
        8.0, gt=0, description="Web console: a sign-in lasts at most this long (and never past "
        "its API key's expiry).")
    console_idle_minutes: float = Field(
        60.0, gt=0, description="Web console: a session unused this long is signed out.")
    console_origins: list[str] = Field(
        default_factory=list, description="Web console: extra origins its forms may be posted "
        "from (scheme://host[:port]), for a proxy that rewrites Host without X-Forwarded-Host.")
    console_secure_cookies: bool = Field(
        True, description="Web console: mark the session cookie Secure (sent over HTTPS only; "
        "browsers accept it from http://localhost and http://127.0.0.1 too). Only turn off "
        "for a plain-HTTP test bench.")
    poll_interval_s: float = Field(0.25, description="Embedded runner idle poll period, seconds.")

    reports_pdf: bool = Field(
        True, description="Render the PDF of QA reports (HTML and JSON are always rendered)."
    )
    blas_threads: int = Field(
        1, ge=1, description="BLAS threads per process. Applied from the environment when the "
        "service package is first imported (before numpy loads), so it is read from "
        "LVMCAL_BLAS_THREADS only; shown here for documentation.")
    failpoint_sleep_before_store_s: float = Field(
        0.0, description="Fault injection for tests: sleep after solving, before storing."
    )

    @property
    def sqlalchemy_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'lvmcal.sqlite3').resolve()}"

    @property
    def distributed(self) -> bool:
        return bool(self.broker_url)


@lru_cache
def get_settings() -> Settings:
    """The process-wide settings (cached; tests clear the cache to change them)."""
    return Settings()
