"""Network use cases. Callers own the transaction (they commit or roll back)."""

from __future__ import annotations

import hashlib
import json

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from schemas.networks import NetworkCreate, Tolerances
from service.audit import append_event
from service.db.models import Network
from service.usecases.errors import Conflict, NotFound, Unprocessable


def create_network(db: Session, body: NetworkCreate, actor: str, *,
                   site: str = "default") -> Network:
    """A new network of ``site``. Network ids are unique across sites (they name a cell in
    URLs), so an id taken by another site is refused like one's own (409)."""
    if db.get(Network, body.id) is not None:
        raise Conflict(f"network id {body.id!r} is taken", field="id", reason="exists")
    net = Network(
        id=body.id, name=body.name, kind=body.kind, description=body.description,
        instruments=[i.model_dump() for i in body.instruments],
        tolerances=body.tolerances.model_dump(), created_by=actor, last_version=0,
        site_id=site,
    )
    db.add(net)
    try:
        with db.begin_nested():  # a concurrent creation of the same id: 409, not a 500
            db.flush()
    except IntegrityError:
        raise Conflict(f"network id {body.id!r} is taken", field="id", reason="exists") from None
    append_event(db, actor=actor, action="network.created", subject_type="network",
                 subject_id=net.id, network_id=net.id, details={"kind": net.kind})
    return net


def get_network(db: Session, network_id: str, *, field: str | None = None,
                for_update: bool = False) -> Network:
    stmt = select(Network).where(Network.id == network_id)
    if for_update:
        stmt = stmt.with_for_update()
    net = db.execute(stmt).scalar_one_or_none()
    if net is None:
        if field:  # named in a body: the body is what is wrong
            raise Unprocessable(f"unknown network {network_id!r}", field=field,
                                reason="unknown_network")
        raise NotFound(f"network {network_id!r} not found")
    return net


def list_networks(db: Session, *, limit: int, after: str | None, site: str,
                  kind: str | None = None) -> list[Network]:
    """The site's networks in id order, after the id ``after``."""
    stmt = select(Network).where(Network.site_id == site).order_by(Network.id).limit(limit)
    if kind:
        stmt = stmt.where(Network.kind == kind)
    if after:
        stmt = stmt.where(Network.id > after)
    return list(db.execute(stmt).scalars())


def set_tolerances(db: Session, network_id: str, tolerances: Tolerances, actor: str) -> Network:
    """Replace a network's QA tolerances (used by reports rendered from now on); audited."""

    def digest(d: dict) -> str:
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    net = get_network(db, network_id, for_update=True)
    before = dict(net.tolerances or {})
    net.tolerances = tolerances.model_dump()
    append_event(db, actor=actor, action="network.tolerances_changed", subject_type="network",
                 subject_id=net.id, network_id=net.id, before_sha256=digest(before),
                 after_sha256=digest(net.tolerances),
                 details={"before": before, "after": net.tolerances})
    return net
