"""Known findings of the contract run, each marked on exactly the items it fails (strict:
once fixed, the mark must go)."""

from __future__ import annotations

import pytest

#: (test, operation in the test id, exception raised, reason); the admin run's coverage
#: phase sends the boundary values that find them
KNOWN_FINDINGS: list[tuple[str, str, type[BaseException], str]] = [
    # fixed: schemas/sessions.py Box (a plan volume step of 5e-324 overflowed int(); now
    # the grid budget refuses it, 422); tests/service/test_hostile_inputs.py keeps the row
]


def pytest_collection_modifyitems(items):
    for item in items:
        for test, operation, exc, reason in KNOWN_FINDINGS:
            if item.name == f"{test}[{operation}]":
                item.add_marker(pytest.mark.xfail(raises=exc, strict=True, reason=reason))
