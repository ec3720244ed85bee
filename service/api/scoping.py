"""Route dependencies: the object named in the path must belong to the caller's site.

Declared as ``dependencies=[Depends(network_in_site)]`` on a route (or a router), they run
before the body is validated, so an object of another site answers 404 whatever is sent
(never a 422 or 403 that would tell it exists).
"""

from __future__ import annotations

from fastapi import Depends
from sqlalchemy.orm import Session

from service.api.deps import db_session
from service.security import Actor, requires
from service.usecases.scope import visible_job, visible_network, visible_session


def network_in_site(network_id: str, db: Session = Depends(db_session),
                    actor: Actor = Depends(requires("read"))) -> None:
    visible_network(db, network_id, actor.site)


def job_in_site(job_id: str, db: Session = Depends(db_session),
                actor: Actor = Depends(requires("read"))) -> None:
    visible_job(db, job_id, actor.site)


def session_in_site(session_id: str, db: Session = Depends(db_session),
                    actor: Actor = Depends(requires("read"))) -> None:
    visible_session(db, session_id, actor.site)
