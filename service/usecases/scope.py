"""Site scoping: what a caller of one site may see of the others (nothing: 404).

Every object hangs off a network, and a network belongs to one site
(``networks.site_id``). Use cases and routes resolve what they are asked for through these
functions, so an object of another site is reported exactly like one that does not exist.
"""

from __future__ import annotations

from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from service.db.models import Network
from service.usecases.errors import NotFound


def visible_network(db: Session, network_id: str, site: str) -> Network:
    """The network if it belongs to ``site``; 404 (as if absent) otherwise."""
    net = db.get(Network, network_id)
    if net is None or net.site_id != site:
        raise NotFound(f"network {network_id!r} not found")
    return net


def require_visible(db: Session, network_id: str, site: str, what: str) -> None:
    """404 with ``what`` ("job 'abc'") unless ``network_id`` belongs to ``site``."""
    net = db.get(Network, network_id)
    if net is None or net.site_id != site:
        raise NotFound(f"{what} not found")


def site_network_ids(site: str) -> Select:
    """``SELECT id FROM networks WHERE site_id = :site`` (for IN filters)."""
    return select(Network.id).where(Network.site_id == site)
