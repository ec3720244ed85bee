"""What every job kind is made of, and what its runner reads and returns.

* :class:`JobContext` — everything a runner may read (the parsed upload, the network, the
  session and, for measurements, the calibration version used).
* :class:`Outcome` — what a runner returns (result, summary, optional new calibration).
* :class:`JobKind` — one job kind: its runner, its QA checks, its figure selection and the
  few facts other code asks about it (family, title, whether it creates a version).

No module here imports :mod:`service.usecases.compute` or the report renderer, so the
kinds and their callers do not import each other.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from service.registry.versions import NewCalibration

Family = Literal["multilateration", "wmps"]

#: ``checks(result, tol, ctx) -> (checks, tables, summary, notes)``; ``result`` normalised.
Checks = Callable[[Mapping[str, Any], Mapping[str, Any], Mapping[str, Any]],
                  tuple[list, list, dict, list]]
#: ``figures(result, tol, context, notes) -> [Figure | None]``; ``result`` normalised, the
#: reference-point figure every kind shows is added by the caller.
Figures = Callable[[Mapping[str, Any], Mapping[str, Any], Mapping[str, Any], list[str]], list]


@dataclass
class JobContext:
    """Everything a runner may read: the parsed upload and, for measurements, the version."""

    job_id: str
    kind: str
    upload: Any
    network: dict[str, Any]
    session: dict[str, Any]
    calibration: dict[str, Any] | None = None  # version row fields + "covariance" ndarray


@dataclass
class Outcome:
    """What a runner returns: JSON-able result, summary, optional new calibration."""

    result: dict[str, Any]
    summary: dict[str, Any]
    calibration: NewCalibration | None = None
    report: dict[str, Any] | None = None


@dataclass(frozen=True)
class JobKind:
    """One job kind, registered in :data:`service.kinds.registry.KINDS`.

    ``run`` computes the job (pure, no writes); ``checks`` builds its QA checks from the
    normalised result; ``figures`` picks and draws its figures; ``normalise`` (optional)
    adds kind-specific keys after the common normalisation of
    :func:`service.reports.checks.normalise`. ``creates_version``: a successful job
    registers a candidate calibration version. ``family`` decides the family-level
    differences (version reports: stations vs transmitters).
    """

    name: str
    family: Family
    title: str
    run: Callable[[JobContext], Outcome]
    checks: Checks
    figures: Figures
    creates_version: bool = False
    normalise: Callable[[dict[str, Any]], dict[str, Any]] | None = None
