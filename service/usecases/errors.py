"""Errors of the use cases; the API maps each to an RFC 9457 problem."""

from __future__ import annotations

from typing import ClassVar


class UseCaseError(Exception):
    status = 400
    title = "Bad request"
    reason = "bad_request"
    headers: ClassVar[dict[str, str]] = {}  # sent with the problem (WWW-Authenticate, Retry-After)

    def __init__(self, detail: str, *, field: str | None = None, reason: str | None = None):
        super().__init__(detail)
        self.detail = detail
        self.field = field
        if reason:
            self.reason = reason


class NotFound(UseCaseError):
    status, title, reason = 404, "Not found", "not_found"


class Conflict(UseCaseError):
    status, title, reason = 409, "Conflict", "conflict"


class Unprocessable(UseCaseError):
    status, title, reason = 422, "Unprocessable content", "invalid"


class Forbidden(UseCaseError):
    status, title, reason = 403, "Forbidden", "forbidden"
