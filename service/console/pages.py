"""The console's pages (``/console/...``, server-rendered, outside the OpenAPI document).

Every page reads through the same use cases and serialisers as the API (networks, versions
and their life cycle, drift, jobs, reports, records, audit), with the actor of the
console session (:mod:`service.console.auth`): the same roles and the same site scoping,
so an object of another site answers 404 here too. Forms that change something carry the
session's CSRF token; life-cycle forms also carry the version's state hash (If-Match), so
a reviewer signs exactly the state they read.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Form, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.routing import APIRoute
from fastapi.templating import Jinja2Templates
from pydantic import ValidationError
from sqlalchemy.orm import Session

from schemas.versions import OVERRIDE_MIN_LENGTH, ActivateBody, ApproveBody, ReasonBody
from service.api.deps import db_session
from service.api.routes import audit as audit_routes
from service.api.routes import jobs as job_routes
from service.api.routes import networks as network_routes
from service.api.routes import reports as report_routes
from service.api.routes import versions as version_routes
from service.console import auth, format
from service.console.plots import drift_svg
from service.dispatch import request_report_refresh
from service.registry import export, history, lifecycle
from service.registry import versions as registry
from service.security import Actor, Unauthorized, keys_exist, normalise_actor
from service.usecases.errors import UseCaseError
from service.usecases.scope import visible_job, visible_network

HERE = Path(__file__).resolve().parent
templates = Jinja2Templates(directory=HERE / "templates")
format.register(templates.env)

#: sent with every console page: no caching of what a key may see, no framing by others,
#: nothing loaded from elsewhere (no script at all)
HEADERS = {"Cache-Control": "no-store", "X-Frame-Options": "SAMEORIGIN",
           "Content-Security-Policy": "default-src 'self'; script-src 'none'; "
           "style-src 'self' 'unsafe-inline'; img-src 'self' data:; frame-ancestors 'self'; "
           "form-action 'self'; base-uri 'none'",
           "Referrer-Policy": "same-origin", "X-Content-Type-Options": "nosniff"}
#: sent with a report shown by the console: the report is a document, never a program
#: (sandboxed, no script, nothing from elsewhere), also when opened alone
DOCUMENT_HEADERS = {"Cache-Control": "no-store", "X-Frame-Options": "SAMEORIGIN",
                    "Content-Security-Policy": "sandbox allow-popups; default-src 'none'; "
                    "style-src 'unsafe-inline'; img-src data:; frame-ancestors 'self'",
                    "X-Content-Type-Options": "nosniff"}
#: units of the tolerances (schemas.networks.Tolerances)
TOLERANCE_UNITS = {"max_parameter_sigma": "mm", "max_standardised_residual": "(|w|, 1)",
                   "max_pdop": "(1)", "mc_ratio_band": "(1)", "max_en": "(1)",
                   "max_rejected_fraction": "(1)", "global_test_alpha": "(1)"}
SIGNIN_REASONS = {"ended": "Your session has ended; sign in again.",
                  "expired": "Your session expired; sign in again.",
                  "revoked": "The API key of your session was revoked or expired.",
                  "signed_out": "You are signed out."}
ACTIONS = ("approve", "reject", "activate", "retire")


def _safe_next(target: str | None) -> str:
    """Only a path inside the console (no scheme, host or '//')."""
    if target and target.startswith("/console") and "//" not in target and "\\" not in target:
        return target
    return "/console/"


def _return_to(request: Request) -> str:
    """Where to go after signing in: this page with its query; for a form post (lost with
    the session) the page it was posted from (the path without its action)."""
    if request.method in ("GET", "HEAD"):
        query = request.url.query
        return request.url.path + (f"?{query}" if query else "")
    return request.url.path.rsplit("/", 1)[0] or "/console/"


class ConsoleRoute(APIRoute):
    """Console routes answer HTML: no session -> the sign-in page; a use-case error -> an
    error page with its status; invalid query parameters -> a 422 page."""

    def get_route_handler(self) -> Callable:
        handler = super().get_route_handler()

        async def route(request: Request) -> Response:
            try:
                return await handler(request)
            except auth.SignInRequired as exc:
                query = {"next": _return_to(request)}
                if exc.reason:
                    query["why"] = exc.reason
                return RedirectResponse(f"/console/sign-in?{urlencode(query)}", 303)
            except UseCaseError as exc:
                return error_page(request, exc.status, exc.title, exc.detail, exc.reason)
            except RequestValidationError as exc:
                detail = "; ".join(f"{'.'.join(map(str, e['loc'][1:])) or e['loc'][0]}: "
                                   f"{e['msg']}" for e in exc.errors()[:10])
                return error_page(request, 422, "Invalid request", detail, "invalid")

        return route


router = APIRouter(prefix="/console", route_class=ConsoleRoute, include_in_schema=False)


@dataclass(frozen=True)
class Viewer:
    """The signed-in actor and the CSRF token of its forms."""

    actor: Actor
    csrf: str


def viewer(request: Request, db: Session = Depends(db_session)) -> Viewer:
    token = request.cookies.get(auth.SESSION_COOKIE)
    try:
        actor = auth.session_actor(db, token)
    finally:
        db.commit()  # end the lookup's transaction (SQLite: release the lock at once)
    return Viewer(actor, auth.csrf_token(token))


def page(request: Request, name: str, ctx: dict[str, Any], status: int = 200,
         who: Viewer | None = None) -> HTMLResponse:
    section = {"jobs.html": "jobs", "audit.html": "audit"}.get(name, "networks")
    ctx = {"actor": who.actor if who else None,
           "csrf": who.csrf if who else None, "section": section, **ctx}
    resp = templates.TemplateResponse(request, name, ctx, status_code=status)
    resp.headers.update(HEADERS)
    return resp


def error_page(request: Request, status: int, title: str, detail: str,
               reason: str) -> HTMLResponse:
    return page(request, "error.html", {"status": status, "title": title, "detail": detail,
                                        "reason": reason}, status)


def _pages(request: Request, cursor: str | None, next_cursor: str | None,
           path: str | None = None) -> dict[str, Any]:
    """Links of a cursor-paged list: ``next`` (this URL, or ``path`` with this query, with
    the list's next_cursor) and ``first`` (the same without a cursor, when not on the first
    page already)."""
    query = {k: v for k, v in request.query_params.items() if k != "cursor" and v}
    path = path or request.url.path
    return {"next": f"{path}?{urlencode({**query, 'cursor': next_cursor})}"
            if next_cursor else None,
            "first": (f"{path}?{urlencode(query)}" if query else path) if cursor else None}


def allowed(permission: str) -> Callable[..., Viewer]:
    """Dependency: the signed-in :class:`Viewer`, refused (403 page) without
    ``permission`` -- the console's :func:`service.security.requires`."""

    def dependency(who: Viewer = Depends(viewer)) -> Viewer:
        who.actor.require_permission(permission)
        return who

    return dependency


# ------------------------------------------------------------------------ sign in / out
@router.get("/sign-in")
def sign_in_form(request: Request, next: str | None = Query(None, max_length=500),
                 why: str | None = Query(None, max_length=20),
                 db: Session = Depends(db_session)) -> HTMLResponse:
    token = auth.signin_token()
    resp = page(request, "sign_in.html", {"next": _safe_next(next),
                                          "insecure": auth.cookie_would_be_dropped(request),
                                          "open_mode": not keys_exist(db),
                                          "notice": SIGNIN_REASONS.get(why or ""),
                                          "error": None, "signin_csrf": token})
    auth.set_signin_cookie(resp, token)
    return resp


@router.post("/sign-in")
def sign_in(request: Request, api_key: str = Form("", max_length=300),
            csrf: str = Form("", max_length=200), next: str = Form("/console/", max_length=500),
            db: Session = Depends(db_session)) -> Response:
    auth.check_csrf(request, csrf, request.cookies.get(auth.SIGNIN_COOKIE))
    try:
        token, _actor = auth.sign_in(db, api_key.strip())
    except Unauthorized as exc:
        db.rollback()
        resp = page(request, "sign_in.html", {"next": _safe_next(next), "open_mode": False,
                                              "insecure": auth.cookie_would_be_dropped(request),
                                              "notice": None, "error": exc.detail,
                                              "signin_csrf": csrf}, 401)
        return resp
    db.commit()
    resp = RedirectResponse(_safe_next(next), 303)
    auth.set_session_cookie(resp, token)
    resp.delete_cookie(auth.SIGNIN_COOKIE, path=auth.COOKIE_PATH)
    return resp


@router.post("/sign-out")
def sign_out(request: Request, csrf: str = Form("", max_length=200),
             db: Session = Depends(db_session)) -> Response:
    token = request.cookies.get(auth.SESSION_COOKIE)
    auth.check_csrf(request, csrf, auth.csrf_token(token) if token else None)
    auth.sign_out(db, token)
    db.commit()
    resp = RedirectResponse("/console/sign-in?why=signed_out", 303)
    auth.clear_session_cookie(resp)
    return resp


# ----------------------------------------------------------------------------- networks
@router.get("/")
@router.get("/networks")
def networks(request: Request, cursor: str | None = Query(None, max_length=300),
             kind: str | None = Query(None, pattern="^(multilateration|wmps)?$"),
             who: Viewer = Depends(allowed("read")),
             db: Session = Depends(db_session)) -> HTMLResponse:
    listed = network_routes.list_networks(limit=50, cursor=cursor, kind=kind or None, db=db,
                                          actor=who.actor)
    overview = registry.versions_overview(db, [n.id for n in listed.items])
    return page(request, "networks.html", {
        "networks": listed.items, "overview": overview, "kind": kind or "",
        **_pages(request, cursor, listed.next_cursor)}, who=who)


@router.get("/networks/{network_id}")
def network(request: Request, network_id: str, cursor: str | None = Query(None, max_length=300),
            who: Viewer = Depends(allowed("read")),
            db: Session = Depends(db_session)) -> HTMLResponse:
    net = visible_network(db, network_id, who.actor.site)
    listed = version_routes.list_versions(network_id, status=None, kind=None, limit=50,
                                          cursor=cursor, order="desc", db=db)
    drift = history.consecutive_drift(db, network_id)  # as GET .../drift/consecutive
    return page(request, "network.html", {
        "net": net, "versions": listed.items, **_pages(request, cursor, listed.next_cursor),
        "drift": drift,
        "drift_svg": drift_svg(drift), "tolerances": net.tolerances or {},
        "tolerance_units": TOLERANCE_UNITS}, who=who)


# ----------------------------------------------------------------------------- versions
def _version_context(db: Session, who: Viewer, network_id: str, number: int,
                     compare: int | None) -> dict[str, Any]:
    net = visible_network(db, network_id, who.actor.site)
    v = registry.get_version(db, network_id, number)
    out = version_routes.version_out(v, version_routes.report_state_of(db, v))
    record = export.version_record(db, network_id, number)
    numbers = registry.version_numbers(db, network_id)
    diff = None
    if compare is not None and compare != number:
        diff = history.diff_versions(db, network_id, compare, number)
    allowed = {a for a in ACTIONS if v.status in lifecycle.TRANSITIONS[a][0]}
    return {"net": net, "v": out, "record": record, "numbers": numbers, "diff": diff,
            "compare": compare, "allowed": allowed, "can_review": who.actor.can("review"),
            "own": normalise_actor(v.created_by) == normalise_actor(who.actor.name),
            "state": registry.state_hash(v), "error": None, "done": None, "form": {},
            "override_min": OVERRIDE_MIN_LENGTH}


@router.get("/networks/{network_id}/versions/{number}")
def version(request: Request, network_id: str, number: version_routes.VersionNumber,
            compare: int | None = Query(None, ge=1, le=2**31 - 1),
            done: str | None = Query(None, pattern="^(approve|reject|activate|retire)$"),
            who: Viewer = Depends(allowed("read")),
            db: Session = Depends(db_session)) -> HTMLResponse:
    ctx = _version_context(db, who, network_id, number, compare)
    ctx["done"] = done
    return page(request, "version.html", ctx, who=who)


@router.post("/networks/{network_id}/versions/{number}/{action}")
def transition(request: Request, network_id: str, action: str,
               number: version_routes.VersionNumber,
               csrf: str = Form("", max_length=200), state: str = Form("", max_length=100),
               meaning: str = Form("", max_length=4000), reason: str = Form("", max_length=4000),
               override: str = Form("", max_length=4000),
               who: Viewer = Depends(viewer), db: Session = Depends(db_session)) -> Response:
    """Approve / reject / activate / retire from the version page's forms, through
    :mod:`service.registry.lifecycle` with the API's bodies (same validation), If-Match =
    the state hash the page showed."""
    form = {"meaning": meaning, "reason": reason, "override": override}
    auth.check_csrf(request, csrf, who.csrf)
    visible_network(db, network_id, who.actor.site)
    if action not in ACTIONS:
        return error_page(request, 404, "Not found", f"no action {action!r}", "not_found")
    ov = {"override": {"reason": override.strip()}} if override.strip() else {}
    try:
        who.actor.require_permission("review")
        if action == "approve":
            body = ApproveBody.model_validate({"meaning": meaning, **ov})
            lifecycle.approve(db, network_id, number, who.actor, body.meaning,
                              override=body.override.reason if body.override else None,
                              if_match=state)
        elif action == "activate":
            body = ActivateBody.model_validate({"reason": reason.strip() or None, **ov})
            lifecycle.activate(db, network_id, number, who.actor, body.reason,
                               override=body.override.reason if body.override else None,
                               if_match=state)
        else:
            body = ReasonBody.model_validate({"reason": reason})
            getattr(lifecycle, action)(db, network_id, number, who.actor, body.reason,
                                       if_match=state)
    except (UseCaseError, ValidationError) as exc:
        db.rollback()
        if isinstance(exc, ValidationError):
            status, message = 422, "; ".join(
                f"{'.'.join(map(str, e['loc'])) or 'form'}: {e['msg']}" for e in exc.errors())
            reason = "invalid"
        else:
            status, message, reason = exc.status, exc.detail, exc.reason
        ctx = _version_context(db, who, network_id, number, None)
        ctx["error"] = {"action": action, "status": status, "message": message,
                        "reason": reason}
        ctx["form"] = {**form, "action": action}
        return page(request, "version.html", ctx, status, who=who)
    db.commit()
    request_report_refresh()  # the version's stored report shows its new state soon
    return RedirectResponse(f"/console/networks/{network_id}/versions/{number}?done={action}",
                            303)


@router.get("/networks/{network_id}/versions/{number}/report.html")
def version_report(request: Request, network_id: str,
                   number: version_routes.VersionNumber, who: Viewer = Depends(allowed("read")),
                   db: Session = Depends(db_session)) -> Response:
    """The version's HTML report: the bytes the API serves at .../report.html."""
    visible_network(db, network_id, who.actor.site)
    resp = report_routes.version_report_response(network_id, number, "html", request, db)
    return _document(request, resp, f"Report of version {number}")


@router.get("/networks/{network_id}/versions/{number}/record.json")
def version_record(request: Request, network_id: str,
                   number: version_routes.VersionNumber, who: Viewer = Depends(allowed("read")),
                   db: Session = Depends(db_session)) -> Response:
    """The calibration record to file, as the API's .../record.json."""
    visible_network(db, network_id, who.actor.site)
    return version_routes.get_record(network_id, number, None, db)


def _document(request: Request, resp: Response, what: str) -> Response:
    """A report response as it is, or (409 pending, 404) a small page saying why not."""
    if resp.status_code == 200:
        resp.headers.update(DOCUMENT_HEADERS)
        return resp
    import json

    try:
        detail = json.loads(resp.body).get("detail", "")
    except ValueError:
        detail = ""
    out = page(request, "document_missing.html", {"what": what, "detail": detail,
                                                  "status": resp.status_code},
               resp.status_code)
    if "retry-after" in resp.headers:
        out.headers["Refresh"] = resp.headers["retry-after"]
    return out


# --------------------------------------------------------------------------------- jobs
@router.get("/jobs")
def jobs(request: Request, network_id: str | None = Query(None, max_length=64),
         status: str | None = Query(None, pattern="^(queued|running|succeeded|failed)?$"),
         kind: str | None = Query(None, max_length=64, pattern=r"^([a-z]+\.[a-z]+)?$"),
         cursor: str | None = Query(None, max_length=300),
         who: Viewer = Depends(allowed("read")),
            db: Session = Depends(db_session)) -> HTMLResponse:
    listed = job_routes.list_jobs(network_id=network_id or None, status_=status or None,
                                  kind=kind or None, limit=50, cursor=cursor, db=db,
                                  actor=who.actor)
    return page(request, "jobs.html", {
        "jobs": listed.items, "filters": {"network_id": network_id or "",
                                          "status": status or "", "kind": kind or ""},
        **_pages(request, cursor, listed.next_cursor)}, who=who)


@router.get("/jobs/{job_id}/report.html")
def job_report(request: Request, job_id: str, who: Viewer = Depends(allowed("read")),
               db: Session = Depends(db_session)) -> Response:
    """A job's HTML report: the bytes the API serves at /v1/jobs/{id}/report.html."""
    visible_job(db, job_id, who.actor.site)
    resp = report_routes.job_report_response(job_id, "html", request, db)
    return _document(request, resp, f"Report of job {job_id}")


# -------------------------------------------------------------------------------- audit
def _audit_context(request: Request, db: Session, who: Viewer, filters: dict[str, str],
                   cursor: str | None) -> dict[str, Any]:
    """The events page as /v1/audit/events lists it (the caller's site, chain order)."""
    listed = audit_routes.get_events(
        network_id=filters["network_id"] or None, subject_id=filters["subject_id"] or None,
        action=filters["action"] or None, actor_name=filters["actor"] or None, limit=100,
        cursor=cursor, db=db, actor=who.actor)
    return {"events": listed.items, "filters": filters,
            # the list's own page, also when shown under the verify form's POST
            **_pages(request, cursor, listed.next_cursor, "/console/audit"),
            "verification": None}


@router.get("/audit")
def audit(request: Request, network_id: str = Query("", max_length=64),
          subject_id: str = Query("", max_length=64), action: str = Query("", max_length=64),
          actor: str = Query("", max_length=200),
          cursor: str | None = Query(None, max_length=300),
          who: Viewer = Depends(allowed("audit")),
          db: Session = Depends(db_session)) -> HTMLResponse:
    filters = {"network_id": network_id, "subject_id": subject_id, "action": action,
               "actor": actor}
    return page(request, "audit.html", _audit_context(request, db, who, filters, cursor),
                who=who)


@router.post("/audit/verify")
def audit_verify(request: Request, csrf: str = Form("", max_length=200),
                 versions: bool = Form(False), who: Viewer = Depends(allowed("audit")),
                 db: Session = Depends(db_session)) -> HTMLResponse:
    """Recompute the chain (and, if asked, every version's hashes) as /v1/audit/verify."""
    auth.check_csrf(request, csrf, who.csrf)
    result = audit_routes.verify(versions=versions, db=db, actor=who.actor)
    empty = {"network_id": "", "subject_id": "", "action": "", "actor": ""}
    ctx = _audit_context(request, db, who, empty, None)
    ctx["verification"] = result
    return page(request, "audit.html", ctx, who=who)


@router.get("/{rest:path}")
def unknown(request: Request, rest: str) -> HTMLResponse:
    """Any other console path: a 404 page (not the API's JSON problem)."""
    return error_page(request, 404, "Not found", f"the console has no page /console/{rest}",
                      "not_found")
