"""Who is calling: bearer tokens from settings, or open development mode.

With ``LVMCAL_API_TOKENS`` set, every request needs ``Authorization: Bearer <token>``
and the token's name and roles are the actor. With no tokens configured (the embedded
default, for a single trusted machine) the actor is taken from ``X-Actor`` and its roles
from ``X-Roles`` (comma-separated; default ``submitter``). Roles: submitter, reviewer, admin.
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass

from fastapi import Depends, Header
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.settings import get_settings
from service.usecases.errors import Forbidden, UseCaseError

_bearer = HTTPBearer(auto_error=False)


class Unauthorized(UseCaseError):
    status, title, reason = 401, "Unauthorized", "unauthorized"


@dataclass(frozen=True)
class Actor:
    name: str
    roles: frozenset[str]

    def require(self, role: str) -> None:
        if role not in self.roles and "admin" not in self.roles:
            raise Forbidden(f"{self.name!r} lacks the {role!r} role", reason="missing_role")


def current_actor(
    creds: HTTPAuthorizationCredentials | None = Depends(_bearer),
    x_actor: str | None = Header(None, max_length=200),
    x_roles: str | None = Header(None, max_length=200),
) -> Actor:
    tokens = get_settings().api_tokens
    if not tokens:
        roles = {r.strip() for r in (x_roles or "submitter").split(",") if r.strip()}
        return Actor(x_actor or "anonymous", frozenset(roles))
    if creds is None:
        raise Unauthorized("missing bearer token")
    for token, who in tokens.items():
        if hmac.compare_digest(token.encode(), creds.credentials.encode()):
            return Actor(who["name"], frozenset(who.get("roles", ["submitter"])))
    raise Unauthorized("unknown bearer token")
