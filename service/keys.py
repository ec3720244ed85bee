"""API key management: create (the key is returned once), list, revoke; the bind rule.

Used by the ``lvmcal keys`` commands and the ``/v1/keys`` routes. Callers own the
transaction. Every creation and revocation is an audit event of the key's site.
"""

from __future__ import annotations

import ipaddress
import re
import secrets
from collections.abc import Iterable
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.audit import append_event
from service.db.models import ApiKey, utcnow
from service.security import KEY_PREFIX, ROLES, SITE_PATTERN, key_digest, normalise_actor
from service.usecases.errors import NotFound, Unprocessable


def create_key(db: Session, *, site: str, name: str, roles: Iterable[str],
               created_by: str, expires_at: datetime | None = None) -> tuple[ApiKey, str]:
    """A new key of ``site`` acting as ``name`` with ``roles``: (row, the key itself).

    The key is not stored (only its SHA-256): show it to its owner now or never.
    """
    roles = sorted(set(roles))
    if not re.match(SITE_PATTERN, site):
        raise Unprocessable(f"site {site!r} must match {SITE_PATTERN}", field="site",
                            reason="bad_site")
    unknown = [r for r in roles if r not in ROLES]
    if not roles or unknown:
        raise Unprocessable(f"roles must be some of {', '.join(ROLES)} (got {roles})",
                            field="roles", reason="bad_role")
    actor = normalise_actor(name)
    if not actor:
        raise Unprocessable("a key needs a name (the actor it acts as)", field="name",
                            reason="missing")
    if expires_at is not None and (expires_at.tzinfo is None or expires_at <= utcnow()):
        raise Unprocessable("expires_at must be a future time with a UTC offset",
                            field="expires_at", reason="bad_expiry")
    key_id = secrets.token_hex(8)
    key = f"{KEY_PREFIX}{key_id}_{secrets.token_urlsafe(32)}"
    row = ApiKey(id=key_id, site_id=site, name=actor, roles=roles, key_sha256=key_digest(key),
                 created_by=normalise_actor(created_by) or "lvmcal", expires_at=expires_at)
    db.add(row)
    db.flush()
    append_event(db, actor=row.created_by, action="key.created", subject_type="api_key",
                 subject_id=key_id, site_id=site,
                 details={"name": actor, "roles": roles,
                          "expires_at": expires_at.isoformat() if expires_at else None})
    return row, key


def list_keys(db: Session, site: str | None = None) -> list[ApiKey]:
    """Keys (never the keys themselves), of one site or all, oldest first."""
    stmt = select(ApiKey).order_by(ApiKey.created_at, ApiKey.id)
    if site is not None:
        stmt = stmt.where(ApiKey.site_id == site)
    return list(db.execute(stmt).scalars())


def revoke_key(db: Session, key_id: str, *, by: str, site: str | None = None) -> ApiKey:
    """Revoke a key at once (idempotent); ``site`` limits it to one site's keys (404)."""
    row = db.get(ApiKey, key_id)
    if row is None or (site is not None and row.site_id != site):
        raise NotFound(f"API key {key_id!r} not found")
    if row.revoked_at is None:
        row.revoked_at, row.revoked_by = utcnow(), normalise_actor(by) or "lvmcal"
        append_event(db, actor=row.revoked_by, action="key.revoked", subject_type="api_key",
                     subject_id=row.id, site_id=row.site_id, details={"name": row.name})
    return row


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost'."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def open_bind_refusal(db: Session, host: str, allow_open: bool) -> str | None:
    """Why the server must not start (None = it may): without any key the service is in
    open development mode, which only a loopback address may serve, unless the operator
    said ``--allow-open`` explicitly."""
    from service.security import keys_exist

    if allow_open or is_loopback(host) or keys_exist(db):
        return None
    return (f"refusing to serve {host} without API keys: open development mode trusts "
            "X-Actor / X-Roles from any client. Create the first admin key with "
            "'lvmcal keys create --site SITE --name NAME --role admin', bind 127.0.0.1, or "
            "pass --allow-open (LVMCAL_ALLOW_OPEN=1) to serve an open network on purpose.")
