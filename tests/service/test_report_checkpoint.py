"""Every QA report prints the audit head with its signed checkpoint; a checkpoint read
back from a report verifies against the chain, and a forged one does not."""

from __future__ import annotations

import numpy as np

from service.audit.chain import verify_chain
from service.audit.checkpoint import ALG, TYPE, VERSION, Checkpoint
from service.db.engine import unit_of_work
from tests.support.jobs import run_upload
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload


def test_job_report_carries_a_checkpoint_that_verifies(client, network):
    rng = np.random.default_rng(21)
    stations, home, targets = selfcal_truth(rng)
    job = run_upload(client, selfcal_upload(network, relative_lengths(
        stations, home, targets, 0.001, rng), 0.001, nominal=stations))
    assert job["status"] == "succeeded"
    audit = client.get(f"/v1/jobs/{job['id']}/report.json").json()["provenance"]["audit"]
    cp = audit["checkpoint"]
    assert audit["available"] and cp["alg"] == ALG and len(cp["signature"]) == 64
    html = client.get(f"/v1/jobs/{job['id']}/report.html").text
    assert 'id="prov-audit-checkpoint"' in html and cp["signature"] in html
    doc = {"type": TYPE, "version": VERSION, "seq": audit["seq"], "hash": audit["hash"], **cp}
    with unit_of_work() as db:
        ok = verify_chain(db, checkpoints=[Checkpoint.from_doc(doc, "report")])
        forged = verify_chain(db, checkpoints=[Checkpoint.from_doc(
            {**doc, "hash": "ab" * 32}, "forged report")])
    assert ok.valid, ok.problems
    assert not forged.valid and any("forged report" in p for p in forged.problems)
