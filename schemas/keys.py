"""API keys as the admin routes show them (never the key itself, except once at creation)."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import AwareDatetime, BaseModel, Field

from schemas.common import SingleLine, Strict

Role = Literal["submitter", "reviewer", "auditor", "admin"]


class KeyCreate(Strict):
    """A new key of the caller's site."""

    name: SingleLine = Field(min_length=1, max_length=200, description="The actor the key acts as "
                      "(a person or a system such as 'mes-cell-7'); compared normalised.")
    roles: list[Role] = Field(min_length=1, max_length=4)
    expires_at: AwareDatetime | None = Field(None, description="Optional expiry (with offset).")


class KeyOut(BaseModel):
    id: str
    site: str
    name: str
    roles: list[str]
    created_by: str
    created_at: datetime
    expires_at: datetime | None
    revoked_at: datetime | None
    revoked_by: str | None


class KeyCreated(KeyOut):
    key: str = Field(description="The key: shown this once, only its SHA-256 is stored.")


class KeyList(BaseModel):
    items: list[KeyOut]
    next_cursor: str | None = None
