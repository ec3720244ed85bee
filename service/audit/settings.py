"""Audit settings (prefix ``LVMCAL_AUDIT_``) and the audit key, which lives outside the database.

* ``LVMCAL_AUDIT_KEY``: the key itself, hex or base64 (at least 16 bytes; 32 recommended).
* ``LVMCAL_AUDIT_KEY_FILE``: a file holding it (same encoding); default
  ``<LVMCAL_DATA_DIR>/audit.key``. Without ``LVMCAL_AUDIT_KEY``, and the file missing, the
  first process that appends an event creates it (32 random bytes, hex, mode 0600) unless
  ``LVMCAL_AUDIT_KEY_CREATE=false``. Distributed deployments give every API and worker the
  same key (a shared secret file) and set ``LVMCAL_AUDIT_KEY_CREATE=false``.
* ``LVMCAL_AUDIT_CHECKPOINT_DIR``: where signed checkpoints of the chain head are written
  and read back by verification; default ``<LVMCAL_DATA_DIR>/audit-checkpoints``.
* ``LVMCAL_AUDIT_RECORD_SLACK_S``: how long before its audit event an approval's or
  activation's recorded time may be (the event is appended after the row is written, in the
  same transaction, possibly after waiting for the chain head's lock).

Three keys are derived from the one configured (HMAC-SHA256 with fixed labels): the chain
key (event MACs), the checkpoint key (checkpoint signatures) and a public key id (16 hex
digits) that names the key in checkpoints and verification results without revealing it.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import logging
import os
import secrets
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

log = logging.getLogger(__name__)

MIN_KEY_BYTES = 16


class AuditSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LVMCAL_AUDIT_", extra="ignore")

    key: SecretStr | None = Field(None, description="The audit key, hex or base64.")
    key_file: Path | None = Field(None, description="File holding the audit key; default "
                                  "<data_dir>/audit.key.")
    key_create: bool = Field(True, description="Create the key file on first use when it "
                             "is missing (embedded mode); false in distributed deployments.")
    checkpoint_dir: Path | None = Field(None, description="Signed checkpoints of the chain "
                                        "head; default <data_dir>/audit-checkpoints.")
    record_slack_s: float = Field(600.0, ge=0, description="Largest delay between an "
                                  "approval / activation and its audit event, seconds.")


_ENV = tuple(f"LVMCAL_AUDIT_{name.upper()}" for name in AuditSettings.model_fields)


def audit_settings() -> AuditSettings:
    """The audit settings as the environment says now (cached per value of the variables,
    so a test or a process that changes them gets the new ones)."""
    return _settings(tuple(os.environ.get(k) for k in _ENV))


@lru_cache(maxsize=8)
def _settings(_env: tuple[str | None, ...]) -> AuditSettings:
    return AuditSettings()


def _data_dir() -> Path:
    from service.settings import get_settings

    return get_settings().data_dir


def key_file_path(s: AuditSettings | None = None) -> Path:
    s = s or audit_settings()
    return (s.key_file or _data_dir() / "audit.key").resolve()


def checkpoint_dir(s: AuditSettings | None = None) -> Path:
    s = s or audit_settings()
    return (s.checkpoint_dir or _data_dir() / "audit-checkpoints").resolve()


class AuditKeyError(RuntimeError):
    """The audit key is missing, malformed, or not the key the chain was written with."""


@dataclass(frozen=True)
class AuditKey:
    """The sub-keys derived from the configured audit key (the key itself is not kept)."""

    chain: bytes
    checkpoint: bytes
    key_id: str
    source: str  # "LVMCAL_AUDIT_KEY" or the key file's path

    @classmethod
    def from_secret(cls, secret: bytes, source: str) -> AuditKey:
        if len(secret) < MIN_KEY_BYTES:
            raise AuditKeyError(f"the audit key from {source} has {len(secret)} bytes; "
                                f"at least {MIN_KEY_BYTES} are needed (32 recommended)")

        def derive(label: str) -> bytes:
            return hmac.new(secret, f"lvmcal/audit/{label}/v1".encode(), hashlib.sha256).digest()

        return cls(chain=derive("chain"), checkpoint=derive("checkpoint"),
                   key_id=derive("key-id").hex()[:16], source=source)


def decode_key(text: str, source: str) -> bytes:
    """Hex (even length) or base64 (standard or URL-safe) text -> bytes."""
    t = text.strip()
    if not t:
        raise AuditKeyError(f"the audit key from {source} is empty")
    if len(t) % 2 == 0 and all(c in "0123456789abcdefABCDEF" for c in t):
        return bytes.fromhex(t)
    try:
        return base64.b64decode(t.replace("-", "+").replace("_", "/") + "=" * (-len(t) % 4),
                                validate=True)
    except (binascii.Error, ValueError):
        raise AuditKeyError(f"the audit key from {source} is neither hex nor base64") from None


@lru_cache(maxsize=8)
def _key_from_text(text: str, source: str) -> AuditKey:
    return AuditKey.from_secret(decode_key(text, source), source)


def _create_key_file(path: Path) -> None:
    """Write a new random key to ``path`` (mode 0600) atomically: the key is written to a
    private temporary file that is then hard-linked into place, so a concurrent creator
    either wins (its key is used) or sees a complete file, never an empty one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".audit-key-", dir=path.parent)  # mode 0600
    try:
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            return
    finally:
        os.unlink(tmp)
    log.warning("created a new audit key in %s (mode 0600): keep it outside the database and "
                "back it up; every process that writes audit events needs the same key", path)


def load_key(*, create: bool = False) -> AuditKey | None:
    """The configured audit key; None when there is none (and ``create`` is false or the
    settings forbid creating it). ``create``: make the key file if it is missing (what the
    first append does; verification never creates a key)."""
    s = audit_settings()
    if s.key is not None:
        return _key_from_text(s.key.get_secret_value(), "LVMCAL_AUDIT_KEY")
    path = key_file_path(s)
    if not path.exists():
        if not (create and s.key_create):
            return None
        _create_key_file(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise AuditKeyError(f"cannot read the audit key file {path}: {exc}") from None
    return _key_from_text(text, str(path))


def require_key() -> AuditKey:
    """The key appends are written with (created on first use if allowed)."""
    key = load_key(create=True)
    if key is None:
        raise AuditKeyError(
            "no audit key: set LVMCAL_AUDIT_KEY, or LVMCAL_AUDIT_KEY_FILE to a file holding "
            f"it ({key_file_path()} does not exist and LVMCAL_AUDIT_KEY_CREATE is false)")
    return key
