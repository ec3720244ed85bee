"""Networks: create, list (cursor pagination), get."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Response, status
from sqlalchemy.orm import Session

from schemas.networks import NetworkCreate, NetworkList, NetworkOut, Tolerances
from service.api.deps import db_session
from service.security import Actor, current_actor
from service.usecases import networks as uc

router = APIRouter(prefix="/networks", tags=["networks"])


@router.post("", status_code=status.HTTP_201_CREATED, response_model=NetworkOut,
             summary="Register a network (a cell's stations or transmitters)")
def create_network(body: NetworkCreate, response: Response, db: Session = Depends(db_session),
                   actor: Actor = Depends(current_actor)) -> NetworkOut:
    net = uc.create_network(db, body, actor.name)
    db.commit()
    response.headers["Location"] = f"/v1/networks/{net.id}"
    return NetworkOut.model_validate(net, from_attributes=True)


@router.get("", response_model=NetworkList, summary="List networks")
def list_networks(limit: int = Query(50, ge=1, le=500), cursor: str | None = None,
                  db: Session = Depends(db_session)) -> NetworkList:
    rows = uc.list_networks(db, limit=limit, after=cursor)
    items = [NetworkOut.model_validate(n, from_attributes=True) for n in rows]
    return NetworkList(items=items, next_cursor=rows[-1].id if len(rows) == limit else None)


@router.get("/{network_id}", response_model=NetworkOut, summary="Get a network")
def get_network(network_id: str, db: Session = Depends(db_session)) -> NetworkOut:
    return NetworkOut.model_validate(uc.get_network(db, network_id), from_attributes=True)


@router.put("/{network_id}/tolerances", response_model=NetworkOut,
            summary="Replace the network's QA tolerances (reviewer role)")
def put_tolerances(network_id: str, body: Tolerances, db: Session = Depends(db_session),
                   actor: Actor = Depends(current_actor)) -> NetworkOut:
    actor.require("reviewer")
    net = uc.set_tolerances(db, network_id, body, actor.name)
    db.commit()
    return NetworkOut.model_validate(net, from_attributes=True)
