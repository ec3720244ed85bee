"""The one table of job kinds: name -> :class:`~service.kinds.base.JobKind`.

A new kind is a module next to this one that defines ``KIND``, plus one line here.
"""

from __future__ import annotations

from service.kinds import (
    multilateration_measure,
    multilateration_plan,
    multilateration_selfcal,
    wmps_import,
    wmps_measure,
    wmps_orientation,
)
from service.kinds.base import Family, JobKind

KINDS: dict[str, JobKind] = {k.name: k for k in (
    multilateration_selfcal.KIND,
    multilateration_measure.KIND,
    multilateration_plan.KIND,
    wmps_orientation.KIND,
    wmps_measure.KIND,
    wmps_import.KIND,
)}


def get_kind(name: str) -> JobKind:
    """The registered kind ``name``; KeyError if there is none."""
    return KINDS[name]


def find_kind(name: str | None) -> JobKind | None:
    """The registered kind ``name``, or None (reports of unknown kinds still render)."""
    return KINDS.get(name) if name else None


def kind_title(name: str | None) -> str | None:
    """The human title of a kind (its name if unknown)."""
    k = find_kind(name)
    return k.title if k is not None else name


def family_of(name: str | None) -> Family | None:
    """The family of a kind (multilateration / wmps), None if unknown."""
    k = find_kind(name)
    return k.family if k is not None else None
