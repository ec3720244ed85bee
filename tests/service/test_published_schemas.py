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


def test_operation_ids_are_stable_readable_and_unique():
    from service.api.app import create_app

    spec = create_app().openapi()
    ids = [op["operationId"] for path in spec["paths"].values() for op in path.values()]
    assert len(ids) == len(set(ids))
    assert not [i for i in ids if "_v1_" in i or i.endswith(("_get", "_post", "_put"))]
    assert {"upload_session", "get_job", "approve_version", "list_audit_events"} <= set(ids)
