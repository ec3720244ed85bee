"""Who is calling, what they may do, and which site they see.

**API keys.** ``lvmcal keys create`` (:mod:`service.keys`) makes a key
``lvmcal_<id>_<secret>`` and prints it once; the database keeps only its SHA-256. A request
sends it as ``Authorization: Bearer <key>`` (or ``X-API-Key: <key>``). Once any key exists
(even a revoked one), every endpoint but liveness and readiness needs a valid key:

* no key, an unknown, revoked or expired key: **401** problem (``unauthorized``) with
  ``WWW-Authenticate: Bearer``;
* a valid key without the role an operation needs: **403** problem (``missing_role``).

**Roles.** ``submitter`` (create networks, upload sessions, read), ``reviewer`` (approve /
reject / activate / retire versions, create networks, set tolerances, read, audit),
``auditor`` (read-only, including the audit chain), ``admin`` (everything of its site,
including keys and webhooks). Each operation names one *permission*; :data:`PERMISSIONS`
says which roles hold it. Every ``/v1`` route but health declares its permission with
:func:`requires` (:func:`route_permissions` reads them; tests/service/test_access.py checks
that none is missing and tries every role on every route).

**Sites.** A key belongs to a site; the networks of other sites, and everything that hangs
off them, answer 404 (:func:`service.usecases.scope.visible_network`).

**Open development mode.** While no key exists the actor comes from ``X-Actor`` (default
``anonymous``), its roles from ``X-Roles`` (comma-separated, default ``submitter``) and its
site from ``X-Site`` (default ``default``). It is for one trusted machine: ``lvmcal serve``
/ ``lvmcal api`` refuse to bind a non-loopback address without keys unless started with
``--allow-open``.

Actor names are compared after normalisation (:func:`normalise_actor`), so the four-eyes
rule cannot be dodged by changing case or spacing.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import unicodedata
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

from fastapi import Depends, Header
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.api.deps import db_session
from service.db.models import ApiKey, utcnow
from service.usecases.errors import Forbidden, UseCaseError

ROLES = ("submitter", "reviewer", "auditor", "admin")

#: permission -> roles that hold it
PERMISSIONS: dict[str, frozenset[str]] = {
    "read": frozenset({"submitter", "reviewer", "auditor", "admin"}),
    "submit": frozenset({"submitter", "admin"}),
    "register": frozenset({"submitter", "reviewer", "admin"}),  # create networks
    "review": frozenset({"reviewer", "admin"}),
    "audit": frozenset({"reviewer", "auditor", "admin"}),
    "admin": frozenset({"admin"}),
}

SITE_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,63}$"
DEFAULT_SITE = "default"
KEY_PREFIX = "lvmcal_"
_KEY_RE = re.compile(r"^lvmcal_([0-9a-f]{16})_([A-Za-z0-9_-]{20,100})$")

_bearer = HTTPBearer(auto_error=False, description="An API key: lvmcal_<id>_<secret>")


class Unauthorized(UseCaseError):
    status, title, reason = 401, "Unauthorized", "unauthorized"
    headers: ClassVar[dict[str, str]] = {"WWW-Authenticate": 'Bearer realm="lvmcal"'}


def normalise_actor(name: str) -> str:
    """The form actor names are stored and compared in: NFKC, case-folded, inner
    whitespace collapsed to one space, ends stripped ("  Rita  Smith" -> "rita smith")."""
    return " ".join(unicodedata.normalize("NFKC", name).casefold().split())


def key_digest(key: str) -> str:
    """SHA-256 (hex) of a whole key, the only form the database holds."""
    return hashlib.sha256(key.encode()).hexdigest()


@dataclass(frozen=True)
class Actor:
    """The caller: normalised name, roles, site, and the key used (None in open mode)."""

    name: str
    roles: frozenset[str]
    site: str = DEFAULT_SITE
    key_id: str | None = None

    def can(self, permission: str) -> bool:
        return bool(self.roles & PERMISSIONS[permission])

    def require(self, role: str) -> None:
        """Refuse (403) unless the actor has ``role`` or is an admin."""
        if role not in self.roles and "admin" not in self.roles:
            raise Forbidden(f"{self.name!r} lacks the {role!r} role", reason="missing_role")

    def require_permission(self, permission: str) -> None:
        if not self.can(permission):
            held = ", ".join(sorted(PERMISSIONS[permission]))
            raise Forbidden(f"{self.name!r} ({', '.join(sorted(self.roles)) or 'no role'}) "
                            f"may not do this: it needs one of the roles {held}",
                            reason="missing_role")


def keys_exist(db: Session) -> bool:
    """True once any key was ever created: the service is then closed to anonymous calls."""
    return db.execute(select(ApiKey.id).limit(1)).first() is not None


def actor_for_key(db: Session, key: str) -> Actor:
    """The actor a presented key stands for; 401 if unknown, revoked or expired."""
    m = _KEY_RE.match(key.strip())
    row = db.get(ApiKey, m.group(1)) if m else None
    if row is None or not hmac.compare_digest(row.key_sha256, key_digest(key.strip())):
        raise Unauthorized("unknown API key")
    if row.revoked_at is not None:
        raise Unauthorized(f"API key {row.id} was revoked")
    if row.expires_at is not None and row.expires_at <= utcnow():
        raise Unauthorized(f"API key {row.id} expired at {row.expires_at.isoformat()}")
    return Actor(row.name, frozenset(row.roles), row.site_id, row.id)


def current_actor(
    creds: HTTPAuthorizationCredentials | None = Depends(_bearer),
    x_api_key: str | None = Header(None, max_length=200, include_in_schema=False),
    x_actor: str | None = Header(None, max_length=200, include_in_schema=False),
    x_roles: str | None = Header(None, max_length=200, include_in_schema=False),
    x_site: str | None = Header(None, max_length=64, include_in_schema=False),
    db: Session = Depends(db_session),
) -> Actor:
    """The request's actor (see the module docstring). Shares the request's session and
    ends its read transaction, so the operation starts a fresh one."""
    try:
        key = creds.credentials if creds is not None else x_api_key
        if key:
            return actor_for_key(db, key)
        if keys_exist(db):
            raise Unauthorized("this service needs an API key (Authorization: Bearer <key>)")
        roles = {r.strip().lower() for r in (x_roles or "submitter").split(",") if r.strip()}
        site = (x_site or DEFAULT_SITE).strip().lower()
        if not re.match(SITE_PATTERN, site):
            raise Unauthorized("X-Site is not a site name")
        return Actor(normalise_actor(x_actor or "") or "anonymous",
                     frozenset(roles & set(ROLES)), site)
    finally:
        db.commit()  # end the lookup's transaction (SQLite: release the lock at once)


def requires(permission: str) -> Callable[..., Actor]:
    """Dependency: the actor, refused with 403 unless it holds ``permission``."""
    if permission not in PERMISSIONS:
        raise ValueError(f"unknown permission {permission!r}")

    def dependency(actor: Actor = Depends(current_actor)) -> Actor:
        actor.require_permission(permission)
        return actor

    dependency.permission = permission  # read by the app's start-up check and the docs
    dependency.__name__ = f"requires_{permission}"
    return dependency


def route_permissions(app) -> dict[str, set[str]]:
    """operationId -> the permissions its dependencies require (empty set: public),
    router-level dependencies included."""

    def walk(dependant, out: set[str]) -> set[str]:
        for dep in dependant.dependencies:
            if getattr(dep.call, "permission", None):
                out.add(dep.call.permission)
            walk(dep, out)
        return out

    from fastapi import routing

    flat = getattr(routing, "_iter_routes_with_context", None)  # FastAPI >= 0.16x
    pairs = flat(app.routes) if flat else ((r, None) for r in app.routes)
    out: dict[str, set[str]] = {}
    for route, ctx in pairs:
        effective = ctx if ctx is not None else route
        if isinstance(route, routing.APIRoute) and effective.dependant is not None:
            out[effective.unique_id] = walk(effective.dependant, set())
    return out
