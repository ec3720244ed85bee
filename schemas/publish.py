"""The published contract: JSON Schema of every public payload and the OpenAPI document.

``python -m schemas.publish`` (re)writes ``schemas/published/``; a test fails when the
committed files differ from what the models generate, so a contract change is always a
visible diff in review. MES integrators can validate their payloads against these files.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from pydantic import TypeAdapter

from schemas.jobs import JobOut, JobResultOut, SessionAccepted
from schemas.networks import NetworkCreate, NetworkOut, Tolerances
from schemas.problems import Problem
from schemas.reports import Report
from schemas.sessions import SessionUpload
from schemas.versions import ApproveBody, ReasonBody, VersionOut

OUT = Path(__file__).resolve().parent / "published"

MODELS = {
    "session-upload": TypeAdapter(SessionUpload),
    "session-accepted": TypeAdapter(SessionAccepted),
    "network-create": TypeAdapter(NetworkCreate),
    "network": TypeAdapter(NetworkOut),
    "tolerances": TypeAdapter(Tolerances),
    "job": TypeAdapter(JobOut),
    "job-result": TypeAdapter(JobResultOut),
    "calibration-version": TypeAdapter(VersionOut),
    "approval": TypeAdapter(ApproveBody),
    "reason": TypeAdapter(ReasonBody),
    "qa-report": TypeAdapter(Report),
    "problem": TypeAdapter(Problem),
}


def documents() -> dict[str, str]:
    """File name -> JSON text of every published document."""
    from service.api.app import create_app

    docs = {}
    for name, adapter in MODELS.items():
        schema = adapter.json_schema()
        schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
        schema["$id"] = f"https://lvmcal.dev/schemas/{name}.json"
        docs[f"{name}.schema.json"] = json.dumps(schema, indent=2, sort_keys=True) + "\n"
    docs["openapi.json"] = json.dumps(create_app().openapi(), indent=2, sort_keys=True) + "\n"
    return docs


def main() -> int:
    OUT.mkdir(exist_ok=True)
    for old in OUT.glob("*.json"):
        old.unlink()
    for name, text in documents().items():
        (OUT / name).write_text(text)
    print(f"wrote {len(MODELS) + 1} documents to {OUT}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
