"""API keys of the caller's site (admin): list, create (the key is shown once), revoke.

The first admin key of a deployment is made on the server with ``lvmcal keys create``.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Response, status
from sqlalchemy.orm import Session

from schemas.keys import KeyCreate, KeyCreated, KeyList, KeyOut
from service.api.deps import db_session
from service.db.models import ApiKey
from service.keys import create_key, list_keys, revoke_key
from service.security import Actor, requires
from service.usecases.pagination import Cursor, decode_cursor, encode_cursor

router = APIRouter(prefix="/keys", tags=["keys"])


def key_out(row: ApiKey) -> KeyOut:
    return KeyOut(id=row.id, site=row.site_id, name=row.name, roles=row.roles,
                  created_by=row.created_by, created_at=row.created_at,
                  expires_at=row.expires_at, revoked_at=row.revoked_at,
                  revoked_by=row.revoked_by)


@router.get("", response_model=KeyList, summary="The site's API keys (admin)")
def list_api_keys(limit: int = Query(100, ge=1, le=500), cursor: Cursor = None,
                  db: Session = Depends(db_session),
                  actor: Actor = Depends(requires("admin"))) -> KeyList:
    after = decode_cursor(cursor, str)
    rows = [k for k in list_keys(db, actor.site) if after is None or k.id > after]
    rows = sorted(rows, key=lambda k: k.id)[:limit]
    return KeyList(items=[key_out(k) for k in rows],
                   next_cursor=encode_cursor(rows[-1].id) if len(rows) == limit else None)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=KeyCreated,
             summary="Create an API key of the site (admin); the key is shown only now")
def create_api_key(body: KeyCreate, response: Response, db: Session = Depends(db_session),
                   actor: Actor = Depends(requires("admin"))) -> KeyCreated:
    row, key = create_key(db, site=actor.site, name=body.name, roles=body.roles,
                          created_by=actor.name, expires_at=body.expires_at)
    db.commit()
    response.headers["Location"] = f"/v1/keys/{row.id}"
    response.headers["Cache-Control"] = "no-store"
    return KeyCreated(**key_out(row).model_dump(), key=key)


@router.post("/{key_id}/revoke", response_model=KeyOut,
             summary="Revoke an API key of the site at once (admin; idempotent)")
def revoke_api_key(key_id: str, db: Session = Depends(db_session),
                   actor: Actor = Depends(requires("admin"))) -> KeyOut:
    row = revoke_key(db, key_id, by=actor.name, site=actor.site)
    db.commit()
    return key_out(row)
