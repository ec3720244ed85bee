"""Signing in to the web console: API key -> server-side session -> HttpOnly cookie.

* **Sign in** with an API key (the same keys, roles and sites as the API,
  :func:`service.security.actor_for_key`). The server makes a random 256-bit token, stores
  only its SHA-256 (:class:`service.db.models.ConsoleSession`) and sends the token as the
  cookie :data:`SESSION_COOKIE`: ``HttpOnly``, ``SameSite=Lax`` (a link from a mail or a
  ticket opens the page signed in; every change is a POST with the CSRF token, which Lax
  never sends cross-site), ``Path=/console`` and ``Secure`` (setting
  ``console_secure_cookies``; browsers accept Secure cookies from http://localhost and
  http://127.0.0.1 as well).
* **Every request** looks the session up again and re-checks its key, so revoking a key
  (or its expiry) ends its console sessions at once. A session also ends when signed out,
  after ``console_session_hours`` or after ``console_idle_minutes`` unused.
* **CSRF.** Every form that changes something carries :func:`csrf_token`, an HMAC of the
  session token (an attacker's page can neither read the cookie nor compute it), and is
  checked with :func:`check_csrf`, which also refuses a cross-site ``Origin`` or
  ``Sec-Fetch-Site``. The sign-in form, before there is a session, uses a double-submit
  token in its own short-lived cookie (:data:`SIGNIN_COOKIE`).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from datetime import timedelta

from fastapi import Request, Response
from sqlalchemy import delete, update
from sqlalchemy.orm import Session

from service.db.models import ApiKey, ConsoleSession, utcnow
from service.security import Actor, actor_for_key
from service.settings import get_settings
from service.usecases.errors import Forbidden

SESSION_COOKIE = "lvmcal_console"
SIGNIN_COOKIE = "lvmcal_console_signin"
COOKIE_PATH = "/console"
#: last_seen_at is written at most this often (a page view is otherwise read-only)
_TOUCH_EVERY = timedelta(seconds=60)
#: sessions past their lifetime are deleted at the next sign-in after this much longer
_KEEP_ENDED = timedelta(days=7)
log = logging.getLogger(__name__)


class SignInRequired(Exception):
    """No (valid) console session: the console answers with the sign-in page. ``reason``:
    "" (no session cookie), "ended" (signed out), "expired" (lifetime or idle timeout),
    "revoked" (its key was revoked or expired)."""

    def __init__(self, reason: str = "") -> None:
        super().__init__(reason or "no console session")
        self.reason = reason


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def csrf_token(session_token: str) -> str:
    """The CSRF token of a session: HMAC-SHA256 of its cookie token (hex)."""
    return hmac.new(session_token.encode(), b"lvmcal-console-csrf", hashlib.sha256).hexdigest()


def sign_in(db: Session, key: str) -> tuple[str, Actor]:
    """Open a session for ``key`` (401 :class:`Unauthorized` if the key is not valid);
    returns the cookie token and the actor. The caller commits."""
    actor = actor_for_key(db, key)
    row = db.get(ApiKey, actor.key_id)
    now = utcnow()
    expires = now + timedelta(hours=get_settings().console_session_hours)
    if row.expires_at is not None:
        expires = min(expires, row.expires_at)
    db.execute(delete(ConsoleSession).where(ConsoleSession.expires_at < now - _KEEP_ENDED))
    token = secrets.token_urlsafe(32)
    db.add(ConsoleSession(id=_digest(token), key_id=row.id, created_at=now, last_seen_at=now,
                          expires_at=expires))
    db.flush()
    log.info("console sign-in: %s (site %s, key %s)", actor.name, actor.site, actor.key_id)
    return token, actor


def sign_out(db: Session, token: str | None) -> None:
    """End the session of ``token`` (nothing if there is none). The caller commits."""
    if token:
        db.execute(update(ConsoleSession).where(ConsoleSession.id == _digest(token),
                                                ConsoleSession.ended_at.is_(None))
                   .values(ended_at=utcnow()))


def session_actor(db: Session, token: str | None) -> Actor:
    """The actor of a console session token; :class:`SignInRequired` if there is no live
    session (unknown, signed out, expired, idle, or its key revoked or expired)."""
    if not token:
        raise SignInRequired()
    row = db.get(ConsoleSession, _digest(token))
    now = utcnow()
    if row is None or row.ended_at is not None:
        raise SignInRequired("ended")
    idle = timedelta(minutes=get_settings().console_idle_minutes)
    if row.expires_at <= now or row.last_seen_at + idle <= now:
        raise SignInRequired("expired")
    key = db.get(ApiKey, row.key_id)
    if key is None or key.revoked_at is not None or (
            key.expires_at is not None and key.expires_at <= now):
        raise SignInRequired("revoked")
    if now - row.last_seen_at >= _TOUCH_EVERY:
        row.last_seen_at = now
    return Actor(key.name, frozenset(key.roles), key.site_id, key.id)


def set_session_cookie(response: Response, token: str) -> None:
    response.set_cookie(SESSION_COOKIE, token, path=COOKIE_PATH, httponly=True,
                        samesite="lax", secure=get_settings().console_secure_cookies,
                        max_age=int(get_settings().console_session_hours * 3600))


def clear_session_cookie(response: Response) -> None:
    response.delete_cookie(SESSION_COOKIE, path=COOKIE_PATH, httponly=True, samesite="lax",
                           secure=get_settings().console_secure_cookies)


def signin_token() -> str:
    """A fresh double-submit token for the sign-in form (:func:`set_signin_cookie`)."""
    return secrets.token_urlsafe(24)


def set_signin_cookie(response: Response, token: str) -> None:
    """The sign-in form's token as a 10-minute cookie (the form posts it back)."""
    response.set_cookie(SIGNIN_COOKIE, token, path=COOKIE_PATH, httponly=True,
                        samesite="strict", secure=get_settings().console_secure_cookies,
                        max_age=600)


def cookie_would_be_dropped(request: Request) -> bool:
    """True when the page came over plain HTTP from a host that is not loopback while the
    session cookie is Secure: the browser would not keep it (sign-in would loop)."""
    if not get_settings().console_secure_cookies:
        return False
    if request.url.scheme == "https" or \
            request.headers.get("x-forwarded-proto", "").lower() == "https":
        return False
    host = (request.url.hostname or "").lower().strip("[]")
    return host not in ("localhost", "127.0.0.1", "::1") and not host.endswith(".localhost")


def _same_origin(request: Request) -> bool:
    """False when the browser says the request comes from another site: Sec-Fetch-Site,
    or an Origin that is neither this host (Host, or X-Forwarded-Host behind a proxy) nor
    one of the setting ``console_origins``."""
    if request.headers.get("sec-fetch-site", "same-origin") not in ("same-origin", "none"):
        return False
    origin = request.headers.get("origin")
    if origin is None:  # not sent by every browser on same-origin posts; the token decides
        return True
    hosts = {request.headers.get("host", "")}
    hosts |= {h.strip() for h in request.headers.get("x-forwarded-host", "").split(",")}
    allowed = {f"{scheme}://{h}" for h in hosts if h for scheme in ("http", "https")}
    return origin in allowed or origin in get_settings().console_origins


def check_csrf(request: Request, submitted: str | None, expected: str | None) -> None:
    """403 (reason ``csrf``) unless ``submitted`` equals ``expected`` and the request does
    not come from another origin."""
    if not (_same_origin(request) and submitted and expected
            and hmac.compare_digest(submitted, expected)):
        raise Forbidden("the form's CSRF token is missing or wrong, or it was sent from "
                        "another site; reload the page and try again", reason="csrf")
