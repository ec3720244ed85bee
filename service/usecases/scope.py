"""Site scoping: what a caller of one site may see of the others (nothing: 404).

Every object hangs off a network, and a network belongs to one site
(``networks.site_id``). Use cases and routes resolve what they are asked for through these
functions, so an object of another site is reported exactly like one that does not exist.
"""

from __future__ import annotations

from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from service.db.models import Job, MeasurementSession, Network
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


def _visible(db: Session, model: type[Job] | type[MeasurementSession], what: str,
             object_id: str, site: str):
    row = db.get(model, object_id)
    if row is None:
        raise NotFound(f"{what} {object_id!r} not found")
    require_visible(db, row.network_id, site, f"{what} {object_id!r}")
    return row


def visible_job(db: Session, job_id: str, site: str) -> Job:
    """The job if its network belongs to ``site``; 404 (as if absent) otherwise."""
    return _visible(db, Job, "job", job_id, site)


def visible_session(db: Session, session_id: str, site: str) -> MeasurementSession:
    """The session if its network belongs to ``site``; 404 (as if absent) otherwise."""
    return _visible(db, MeasurementSession, "session", session_id, site)
