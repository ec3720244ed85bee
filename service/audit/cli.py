"""The audit commands of ``lvmcal`` (wired into :mod:`service.cli`).

    lvmcal audit-checkpoint [--out FILE]          a signed checkpoint of the chain head
    lvmcal audit-verify [--versions] [--checkpoint FILE ...]

``audit-checkpoint`` prints the checkpoint, keeps it in the checkpoint directory and, with
``--out``, writes it to FILE too (put that somewhere the database owner cannot write: it is
what proves later that the chain was not truncated or rewritten). ``audit-verify`` checks
the chain, the checkpoints (the directory's and each ``--checkpoint``) and the records;
exit code 1 on any problem (or when the audit key is missing: MACs unchecked).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_checkpoint_parser(sub: argparse._SubParsersAction) -> None:
    sp = sub.add_parser("audit-checkpoint",
                        help="print a signed checkpoint of the audit chain head and keep it "
                             "in LVMCAL_AUDIT_CHECKPOINT_DIR")
    sp.add_argument("--out", type=Path, help="also write the checkpoint to this file")


def add_verify_arguments(sp: argparse.ArgumentParser) -> None:
    """The options of ``audit-verify`` besides ``--versions``."""
    sp.add_argument("--checkpoint", type=Path, action="append", default=[], metavar="FILE",
                    help="a checkpoint file (lvmcal audit-checkpoint --out) to check the "
                         "chain against; may be repeated")


def checkpoint_command(args: argparse.Namespace) -> int:
    from service.audit.checkpoint import take
    from service.db.engine import unit_of_work

    with unit_of_work() as db:
        doc = take(db, out=getattr(args, "out", None))
    print(json.dumps(doc, indent=2))
    return 0 if doc.get("signature") else 1


def verify_command(args: argparse.Namespace) -> int:
    from service.audit.chain import verify_chain
    from service.audit.checkpoint import Checkpoint
    from service.db.engine import unit_of_work

    extra = [Checkpoint.read(p) for p in getattr(args, "checkpoint", None) or []]
    with unit_of_work() as db:
        res = verify_chain(db, checkpoints=extra)
        out = {"valid": res.valid, "events": res.events, "head_hash": res.head_hash,
               "problems": list(res.problems), "keyed_events": res.keyed_events,
               "key_id": res.key_id, "checkpoints": res.checkpoints, "records": res.records}
        if getattr(args, "versions", False):
            from service.registry.versions import verify_all_versions

            out["versions_checked"], problems = verify_all_versions(db)
            out["problems"] += problems
            out["valid"] = not out["problems"]
    print(json.dumps(out, indent=2))
    return 0 if out["valid"] else 1
