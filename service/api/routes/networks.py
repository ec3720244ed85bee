"""Networks: create, list (cursor pagination), get."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Query, Response, status
from sqlalchemy.orm import Session

from schemas.networks import NetworkCreate, NetworkList, NetworkOut, Tolerances
from service.api.deps import db_session
from service.api.scoping import network_in_site
from service.security import Actor, requires
from service.usecases import networks as uc
from service.usecases.pagination import Cursor, decode_cursor, encode_cursor
from service.usecases.scope import visible_network

router = APIRouter(prefix="/networks", tags=["networks"])


@router.post("", status_code=status.HTTP_201_CREATED, response_model=NetworkOut,
             summary="Register a network (a cell's stations or transmitters)")
def create_network(body: NetworkCreate, response: Response, db: Session = Depends(db_session),
                   actor: Actor = Depends(requires("register"))) -> NetworkOut:
    """The network belongs to the caller's site. Tolerances other than the defaults may
    only be set by a reviewer or an admin (403 otherwise), as on the tolerances route."""
    if "tolerances" in body.model_fields_set:
        actor.require_permission("review")
    net = uc.create_network(db, body, actor.name, site=actor.site)
    db.commit()
    response.headers["Location"] = f"/v1/networks/{net.id}"
    return NetworkOut.model_validate(net, from_attributes=True)


@router.get("", response_model=NetworkList, summary="List networks")
def list_networks(limit: int = Query(50, ge=1, le=500), cursor: Cursor = None,
                  kind: Literal["multilateration", "wmps"] | None = None,
                  db: Session = Depends(db_session),
                  actor: Actor = Depends(requires("read"))) -> NetworkList:
    after = decode_cursor(cursor, str)
    rows = uc.list_networks(db, limit=limit, after=after, site=actor.site, kind=kind)
    items = [NetworkOut.model_validate(n, from_attributes=True) for n in rows]
    return NetworkList(items=items,
                       next_cursor=encode_cursor(rows[-1].id) if len(rows) == limit else None)


@router.get("/{network_id}", response_model=NetworkOut, summary="Get a network",
            dependencies=[Depends(network_in_site)])
def get_network(network_id: str, db: Session = Depends(db_session),
                actor: Actor = Depends(requires("read"))) -> NetworkOut:
    return NetworkOut.model_validate(visible_network(db, network_id, actor.site),
                                     from_attributes=True)


@router.put("/{network_id}/tolerances", response_model=NetworkOut,
            dependencies=[Depends(network_in_site)],
            summary="Replace the network's QA tolerances (reviewer role)")
def put_tolerances(network_id: str, body: Tolerances, db: Session = Depends(db_session),
                   actor: Actor = Depends(requires("review"))) -> NetworkOut:
    net = uc.set_tolerances(db, network_id, body, actor.name)
    db.commit()
    return NetworkOut.model_validate(net, from_attributes=True)
