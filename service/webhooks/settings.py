"""Webhook settings, read from the environment (prefix ``LVMCAL_WEBHOOK_``).

How long a silent sender keeps its lease is the service's ``stale_after_s`` (renewed every
``heartbeat_s``), as for jobs: one setting says when a worker is presumed dead.
"""

from __future__ import annotations

import random
from functools import lru_cache

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class WebhookSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LVMCAL_WEBHOOK_", extra="ignore")

    timeout_s: float = Field(10.0, gt=0, description="HTTP timeout of one attempt (connect, "
                             "each read / write), seconds.")
    max_attempts: int = Field(10, ge=1, description="Attempts before a delivery is failed.")
    backoff_base_s: float = Field(10.0, gt=0, description="Delay after the first failure.")
    backoff_max_s: float = Field(6 * 3600.0, gt=0, description="Longest delay between tries.")
    batch: int = Field(20, ge=1, description="Deliveries a worker sends per pass.")


@lru_cache
def webhook_settings() -> WebhookSettings:
    """The process-wide webhook settings (cached; tests clear the cache to change them)."""
    return WebhookSettings()


def retry_delay(failed_attempts: int, s: WebhookSettings | None = None) -> float:
    """Seconds to wait after ``failed_attempts`` failures: exponential (base, 2 base, 4 base
    ... capped at ``backoff_max_s``) with jitter, a uniform factor in [0.5, 1], so
    receivers coming back are not hit by every sender at once."""
    s = s or webhook_settings()
    step = min(s.backoff_max_s, s.backoff_base_s * 2.0 ** min(max(failed_attempts - 1, 0), 60))
    return step * random.uniform(0.5, 1.0)
