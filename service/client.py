"""A small typed client of the lvmcal API, written against the published OpenAPI document
(``schemas/published/openapi.json``); ``lvmcal submit`` uses it.

Every request goes through one operation of :data:`OPERATIONS` (operationId -> method and
path template, as published; ``tests/service/test_client.py`` checks each against the
document, so the client cannot drift from the contract). Answers are the documented JSON
bodies as dicts; errors raise:

* :class:`ApiError` for any 4xx / 5xx answer, with the RFC 9457 problem document;
* :class:`ServiceUnreachable` when no answer came (connection refused, DNS, timeout).

Both render as one line (``str(exc)``) fit for a command line.

    with LvmcalClient("http://127.0.0.1:8000", key=os.environ.get("LVMCAL_API_KEY")) as api:
        job = api.upload_session(session)["job"]
        job = api.wait_for_job(job["id"])
        verdict = api.get_job_report(job["id"])["verdict"]["status"]
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping
from typing import Any, Literal
from urllib.parse import quote

import httpx

DEFAULT_URL = "http://127.0.0.1:8000"
ReportFormat = Literal["json", "html", "pdf"]

#: operationId -> (method, path template) of every operation the client calls
OPERATIONS: dict[str, tuple[str, str]] = {
    "liveness": ("GET", "/v1/health/live"),
    "readiness": ("GET", "/v1/health/ready"),
    "create_network": ("POST", "/v1/networks"),
    "list_networks": ("GET", "/v1/networks"),
    "get_network": ("GET", "/v1/networks/{network_id}"),
    "put_tolerances": ("PUT", "/v1/networks/{network_id}/tolerances"),
    "upload_session": ("POST", "/v1/sessions"),
    "get_session": ("GET", "/v1/sessions/{session_id}"),
    "get_session_raw": ("GET", "/v1/sessions/{session_id}/raw"),
    "list_jobs": ("GET", "/v1/jobs"),
    "get_job": ("GET", "/v1/jobs/{job_id}"),
    "get_job_result": ("GET", "/v1/jobs/{job_id}/result"),
    "get_job_report_as": ("GET", "/v1/jobs/{job_id}/report.{fmt}"),
    "list_versions": ("GET", "/v1/networks/{network_id}/versions"),
    "get_active_version": ("GET", "/v1/networks/{network_id}/versions/active"),
    "get_version": ("GET", "/v1/networks/{network_id}/versions/{number}"),
    "get_version_covariance": ("GET", "/v1/networks/{network_id}/versions/{number}/covariance"),
    "diff_versions": ("GET", "/v1/networks/{network_id}/versions/diff"),
    "approve_version": ("POST", "/v1/networks/{network_id}/versions/{number}/approve"),
    "reject_version": ("POST", "/v1/networks/{network_id}/versions/{number}/reject"),
    "activate_version": ("POST", "/v1/networks/{network_id}/versions/{number}/activate"),
    "retire_version": ("POST", "/v1/networks/{network_id}/versions/{number}/retire"),
    "get_version_report_as": ("GET",
                              "/v1/networks/{network_id}/versions/{number}/report.{fmt}"),
    "list_audit_events": ("GET", "/v1/audit/events"),
    "verify_audit_chain": ("GET", "/v1/audit/verify"),
    "list_api_keys": ("GET", "/v1/keys"),
    "create_api_key": ("POST", "/v1/keys"),
    "revoke_api_key": ("POST", "/v1/keys/{key_id}/revoke"),
}


class ServiceUnreachable(Exception):
    """No answer from the service at ``url`` (the transport error is ``__cause__``)."""

    def __init__(self, url: str, error: Exception):
        super().__init__(f"cannot reach the service at {url} ({type(error).__name__}: "
                         f"{error or 'no answer'})")
        self.url = url


class ApiError(Exception):
    """A 4xx / 5xx answer: ``status`` and the ``problem`` document (RFC 9457)."""

    def __init__(self, status: int, problem: dict[str, Any]):
        self.status, self.problem = status, problem
        title = problem.get("title") or "error"
        errors = problem.get("errors") or []
        if errors:
            why = "; ".join(f"{e.get('field')}: {e.get('reason')} ({e.get('message')})"
                            for e in errors[:3]) + ("; ..." if len(errors) > 3 else "")
        else:
            why = problem.get("detail") or ""
        line = f"HTTP {status} {title}" + (f": {why}" if why else "")
        super().__init__(" ".join(line.split()))

    @property
    def reason(self) -> str | None:
        """The problem type's last segment (``unauthorized``, ``validation``, ...)."""
        kind = self.problem.get("type") or ""
        return kind.rsplit("/", 1)[-1] if kind.startswith("http") else None


def _problem_of(response: httpx.Response) -> dict[str, Any]:
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and "status" in body and "title" in body:
        return body
    text = " ".join(response.text.split())[:200]
    return {"type": "about:blank", "title": response.reason_phrase or "error",
            "status": response.status_code, "detail": text or None, "errors": []}


class LvmcalClient:
    """The API at ``url`` with an API key (None: open development mode). ``http`` is any
    ``httpx.Client``-like object to use instead of a new one (a test client, a transport
    to an in-process app); ``headers`` are sent with every request (e.g. ``X-Actor``)."""

    def __init__(self, url: str = DEFAULT_URL, *, key: str | None = None,
                 timeout: float = 60.0, http: Any = None,
                 headers: Mapping[str, str] | None = None):
        self.url = url.rstrip("/")
        self._headers = dict(headers or {})
        if key:
            self._headers["Authorization"] = f"Bearer {key}"
        self._owned = http is None
        self._http = http if http is not None else httpx.Client(base_url=self.url,
                                                                 timeout=timeout)

    def __enter__(self) -> LvmcalClient:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def close(self) -> None:
        if self._owned:
            self._http.close()

    # -- transport ------------------------------------------------------------------------

    def call(self, operation: str, *, params: Mapping[str, Any] | None = None,
             json_body: Any = None, content: bytes | None = None,
             files: Any = None, data: Any = None, headers: Mapping[str, str] | None = None,
             **path: Any) -> httpx.Response:
        """One operation of :data:`OPERATIONS`, its path parameters as keywords; raises
        :class:`ApiError` on 4xx / 5xx and :class:`ServiceUnreachable` without an answer."""
        method, template = OPERATIONS[operation]
        url = template.format(**{k: quote(str(v), safe="") for k, v in path.items()})
        query = {k: v for k, v in (params or {}).items() if v is not None}
        kwargs: dict[str, Any] = {"params": query, "headers": {**self._headers,
                                                              **(headers or {})}}
        if json_body is not None:
            kwargs["json"] = json_body
        if content is not None:
            kwargs["content"] = content
        if files is not None:
            kwargs["files"] = files
        if data is not None:
            kwargs["data"] = data
        try:
            response = self._http.request(method, url, **kwargs)
        except httpx.TransportError as exc:
            raise ServiceUnreachable(self.url, exc) from exc
        if response.status_code >= 400:
            raise ApiError(response.status_code, _problem_of(response))
        return response

    def _json(self, operation: str, **kwargs: Any) -> Any:
        return self.call(operation, **kwargs).json()

    # -- health ---------------------------------------------------------------------------

    def liveness(self) -> dict:
        return self._json("liveness")

    def readiness(self) -> dict:
        """The readiness checks; a 503 (not ready) raises :class:`ApiError` with them."""
        return self._json("readiness")

    # -- networks -------------------------------------------------------------------------

    def create_network(self, network: Mapping[str, Any]) -> dict:
        return self._json("create_network", json_body=dict(network))

    def list_networks(self, *, limit: int | None = None, cursor: str | None = None) -> dict:
        return self._json("list_networks", params={"limit": limit, "cursor": cursor})

    def get_network(self, network_id: str) -> dict:
        return self._json("get_network", network_id=network_id)

    def put_tolerances(self, network_id: str, tolerances: Mapping[str, Any]) -> dict:
        return self._json("put_tolerances", network_id=network_id, json_body=dict(tolerances))

    # -- sessions and jobs ----------------------------------------------------------------

    def upload_session(self, session: Mapping[str, Any] | bytes, *,
                       tables: Mapping[str, bytes | str] | None = None,
                       idempotency_key: str | None = None, rerun: bool = False) -> dict:
        """Upload a session (a dict, or JSON bytes as they are); with ``tables`` (CSV by
        table name: ``lengths``, ``absolute``, ``angles``) as multipart/form-data. Returns
        the acceptance ({session_id, sha256, job}); the job is queued (or, for a repeated
        Idempotency-Key with the same body, the original one). Bytes uploaded before
        without a key answer 409 ``duplicate_session`` unless ``rerun``."""
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        params = {"rerun": "true"} if rerun else None
        raw = session if isinstance(session, bytes) else json.dumps(session).encode()
        if tables:
            files = [("session", ("session.json", raw, "application/json"))]
            files += [(name, (f"{name}.csv", body.encode() if isinstance(body, str) else body,
                              "text/csv")) for name, body in tables.items()]
            return self._json("upload_session", files=files, headers=headers, params=params)
        return self._json("upload_session", content=raw, params=params,
                          headers={**headers, "Content-Type": "application/json"})

    def get_session(self, session_id: str) -> dict:
        return self._json("get_session", session_id=session_id)

    def get_session_raw(self, session_id: str) -> bytes:
        return self.call("get_session_raw", session_id=session_id).content

    def list_jobs(self, *, network_id: str | None = None, status: str | None = None,
                  limit: int | None = None, cursor: str | None = None) -> dict:
        return self._json("list_jobs", params={"network_id": network_id, "status": status,
                                               "limit": limit, "cursor": cursor})

    def get_job(self, job_id: str) -> dict:
        return self._json("get_job", job_id=job_id)

    def wait_for_job(self, job_id: str, *, timeout: float = 300.0, poll: float = 0.5,
                     pause: Callable[[float], None] = time.sleep) -> dict:
        """The job once it is no longer queued or running, or as it is after ``timeout``
        seconds (check its status). Polls every ``poll`` s, or as the job's Retry-After
        says (at most 5 s)."""
        deadline = time.monotonic() + timeout
        response = self.call("get_job", job_id=job_id)
        job = response.json()
        while job["status"] in ("queued", "running") and time.monotonic() < deadline:
            wait = poll
            retry = response.headers.get("Retry-After", "")
            if retry.isdigit():
                wait = min(max(float(retry), poll), 5.0)
            pause(max(0.0, min(wait, deadline - time.monotonic())))
            response = self.call("get_job", job_id=job_id)
            job = response.json()
        return job

    def get_job_result(self, job_id: str) -> dict:
        """A succeeded job's result; 409 (not finished) raises :class:`ApiError`."""
        return self._json("get_job_result", job_id=job_id)

    def get_job_report(self, job_id: str, fmt: ReportFormat = "json") -> Any:
        """The job's QA report: a dict (json), str (html) or bytes (pdf)."""
        return self._report(self.call("get_job_report_as", job_id=job_id, fmt=fmt), fmt)

    # -- calibration versions -------------------------------------------------------------

    def list_versions(self, network_id: str, *, status: str | None = None,
                      kind: str | None = None, limit: int | None = None,
                      cursor: str | None = None, order: str | None = None) -> dict:
        """One page of versions by number (``order="desc"``: newest first)."""
        return self._json("list_versions", network_id=network_id,
                          params={"status": status, "kind": kind, "limit": limit,
                                  "cursor": cursor, "order": order})

    def get_version(self, network_id: str, number: int) -> dict:
        return self._json("get_version", network_id=network_id, number=number)

    def get_active_version(self, network_id: str) -> dict:
        return self._json("get_active_version", network_id=network_id)

    def get_version_covariance(self, network_id: str, number: int) -> dict:
        return self._json("get_version_covariance", network_id=network_id, number=number)

    def get_consecutive_drift(self, network_id: str, **params: Any) -> dict:
        """Each station's drift between consecutive versions (``last``, ``alpha``,
        ``correction``)."""
        return self._json("get_consecutive_drift", network_id=network_id, params=params)

    def diff_versions(self, network_id: str, from_: int, to: int, **params: Any) -> dict:
        return self._json("diff_versions", network_id=network_id,
                          params={"from": from_, "to": to, **params})

    def approve_version(self, network_id: str, number: int, meaning: str, *,
                        override: str | None = None, if_match: str | None = None) -> dict:
        """Approve a candidate with the meaning of the signature; a version whose QA
        verdict is not pass needs ``override`` (the written reason)."""
        return self._transition("approve_version", network_id, number, if_match,
                                meaning=meaning, override=override)

    def reject_version(self, network_id: str, number: int, reason: str, *,
                       if_match: str | None = None) -> dict:
        return self._transition("reject_version", network_id, number, if_match, reason=reason)

    def activate_version(self, network_id: str, number: int, *, reason: str | None = None,
                         override: str | None = None, if_match: str | None = None) -> dict:
        return self._transition("activate_version", network_id, number, if_match,
                                reason=reason, override=override)

    def retire_version(self, network_id: str, number: int, reason: str, *,
                       if_match: str | None = None) -> dict:
        return self._transition("retire_version", network_id, number, if_match, reason=reason)

    def get_version_report(self, network_id: str, number: int,
                           fmt: ReportFormat = "json") -> Any:
        return self._report(self.call("get_version_report_as", network_id=network_id,
                                      number=number, fmt=fmt), fmt)

    # -- audit and keys -------------------------------------------------------------------

    def list_audit_events(self, **params: Any) -> dict:
        """Filters: network_id, subject_id, action, limit, cursor."""
        return self._json("list_audit_events", params=params)

    def verify_audit_chain(self, *, versions: bool = False) -> dict:
        return self._json("verify_audit_chain", params={"versions": str(versions).lower()})

    def list_api_keys(self, *, limit: int | None = None, cursor: str | None = None) -> dict:
        return self._json("list_api_keys", params={"limit": limit, "cursor": cursor})

    def create_api_key(self, name: str, roles: list[str], *,
                       expires_at: str | None = None) -> dict:
        """A new key of the caller's site; the answer's ``key`` is shown only this once."""
        body: dict[str, Any] = {"name": name, "roles": list(roles)}
        if expires_at:
            body["expires_at"] = expires_at
        return self._json("create_api_key", json_body=body)

    def revoke_api_key(self, key_id: str) -> dict:
        return self._json("revoke_api_key", key_id=key_id)

    # -- helpers --------------------------------------------------------------------------

    def _transition(self, operation: str, network_id: str, number: int,
                    if_match: str | None, override: str | None = None,
                    **fields: str | None) -> dict:
        """A life-cycle transition; ``override`` is the written reason for a version whose
        QA verdict is not pass."""
        body: dict[str, Any] = {k: v for k, v in fields.items() if v is not None}
        if override:
            body["override"] = {"reason": override}
        headers = {"If-Match": if_match} if if_match else None
        return self._json(operation, network_id=network_id, number=number, json_body=body,
                          headers=headers)

    @staticmethod
    def _report(response: httpx.Response, fmt: ReportFormat) -> Any:
        if fmt == "json":
            return response.json()
        return response.text if fmt == "html" else response.content
