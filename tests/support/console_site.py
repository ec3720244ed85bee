"""The people, networks and sessions the console tests (HTTP and browser) start from.

Site plant-a: Sam (submitter), Rita (reviewer), Rob (submitter and reviewer: he reviews
others' work but uploads too), Ann (auditor); site plant-b: Bea (admin). cell-a gets
versions 1 and 2 from Sam and 3 from Rob, all passing; cell-f has tolerances no session can
meet (its version 1 fails); cell-b belongs to plant-b.
"""

from __future__ import annotations

import numpy as np

from service.db.engine import unit_of_work
from service.keys import create_key
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload

PEOPLE = (("Sam", "plant-a", ["submitter"]), ("Rita", "plant-a", ["reviewer"]),
          ("Rob", "plant-a", ["submitter", "reviewer"]), ("Ann", "plant-a", ["auditor"]),
          ("Bea", "plant-b", ["admin"]))
#: (who registers it, body)
NETWORKS = (("Sam", {"id": "cell-a", "name": "Wing cell A", "kind": "multilateration"}),
            ("Rita", {"id": "cell-f", "name": "Fixture cell F", "kind": "multilateration",
                      "tolerances": {"max_parameter_sigma": 1e-6}}),
            ("Bea", {"id": "cell-b", "name": "Plant B cell", "kind": "multilateration"}))
#: (who uploads, network, seed), in version order. Seeds whose sessions pass the default
#: tolerances (seed 4 does not: its geometry gives a station sigma of 0.0505 mm > 0.05 mm).
UPLOADS = (("Sam", "cell-a", 3), ("Sam", "cell-a", 5), ("Rob", "cell-a", 6),
           ("Sam", "cell-f", 7), ("Bea", "cell-b", 8))


def create_people() -> dict[str, str]:
    """An API key for each of :data:`PEOPLE` (in the test's database): name -> key."""
    with unit_of_work() as db:
        return {name: create_key(db, site=site, name=name, roles=roles, created_by="test")[1]
                for name, site, roles in PEOPLE}


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def selfcal_body(network: str, seed: int) -> dict:
    """A self-calibration of the paper's layout (20 random targets, 1 um noise) from
    ``seed``, with the true stations as nominals."""
    rng = np.random.default_rng(seed)
    stations, home, targets = selfcal_truth(rng)
    lengths = relative_lengths(stations, home, targets, 0.001, rng)
    return selfcal_upload(network, lengths, 0.001, nominal=stations)


def populate(client, keys: dict[str, str]) -> list[tuple[str, str]]:
    """Register :data:`NETWORKS` and upload :data:`UPLOADS` through ``client`` (httpx or a
    TestClient); returns (who, job id) per upload, in order."""
    for who, body in NETWORKS:
        r = client.post("/v1/networks", json=body, headers=auth(keys[who]))
        assert r.status_code == 201, r.text
    jobs = []
    for who, network, seed in UPLOADS:
        r = client.post("/v1/sessions", json=selfcal_body(network, seed),
                        headers=auth(keys[who]))
        assert r.status_code == 202, r.text
        jobs.append((who, r.json()["job"]["id"]))
    return jobs
