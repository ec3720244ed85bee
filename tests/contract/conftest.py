"""Known findings of the contract run, each marked on exactly the items it fails (strict:
once fixed, the mark must go)."""

from __future__ import annotations

import pytest

#: (test, operation in the test id, exception raised, reason); the admin run's coverage
#: phase sends the boundary values that find them
KNOWN_FINDINGS = [
    ("test_operation_conforms_as_admin", "POST /v1/sessions", OverflowError,
     "schemas/sessions.py Box._order: int((b - a) / step) overflows for a tiny positive "
     "step (5e-324): 500 instead of 422 (multilateration.plan data.volume.step)"),
]


def pytest_collection_modifyitems(items):
    for item in items:
        for test, operation, exc, reason in KNOWN_FINDINGS:
            if item.name == f"{test}[{operation}]":
                item.add_marker(pytest.mark.xfail(raises=exc, strict=True, reason=reason))
