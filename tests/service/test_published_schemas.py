"""The committed contract in schemas/published/ is what the models generate."""

from __future__ import annotations

import json

from schemas.publish import OUT, documents


def test_published_schemas_are_up_to_date():
    docs = documents()
    committed = {p.name: p.read_text() for p in OUT.glob("*.json")}
    stale = sorted(n for n in docs if committed.get(n) != docs[n])
    extra = sorted(set(committed) - set(docs))
    assert not stale and not extra, (
        f"schemas/published is out of date ({stale or extra}): run python -m schemas.publish")


def test_upload_schema_rejects_what_the_api_rejects():
    schema = json.loads(documents()["session-upload.schema.json"])
    assert schema["discriminator"]["propertyName"] == "kind"
    kinds = set(schema["discriminator"]["mapping"])
    assert kinds == {"multilateration.selfcal", "multilateration.measure",
                     "multilateration.plan", "wmps.orientation", "wmps.measure",
                     "wmps.import"}
    selfcal = schema["$defs"]["MultilaterationSelfCalData"]
    assert selfcal["additionalProperties"] is False and "lengths" in selfcal["required"]
