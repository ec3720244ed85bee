"""The committed contract in schemas/published/ is what the models generate."""

from __future__ import annotations

import json
import re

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


def test_published_openapi_is_the_contract():
    """The committed document is the post-processed one: problems, not FastAPI's
    validation models; a security scheme; an example of every session kind."""
    spec = json.loads(documents()["openapi.json"])
    assert "HTTPValidationError" not in json.dumps(spec)
    assert set(spec["components"]["securitySchemes"]) == {"bearerAuth", "apiKeyHeader"}
    upload = spec["paths"]["/v1/sessions"]["post"]["requestBody"]["content"]
    assert set(upload["application/json"]["examples"]) == {
        "multilateration.selfcal", "multilateration.measure", "multilateration.plan",
        "wmps.orientation", "wmps.measure", "wmps.import"}
    ids = [op["operationId"] for path in spec["paths"].values() for op in path.values()]
    assert all(re.fullmatch(r"[a-z]+(_[a-z0-9]+)*", i) for i in ids), ids
