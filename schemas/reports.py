"""The QA report of a job or a calibration version (published JSON schema).

A report is a list of *checks*, each with the figure it judges (``value``), its threshold,
its status and, where one exists, the plot that shows it; an overall ``verdict`` (fail if any
check fails; a calibration version's report reuses its job's checks, so both show one
verdict; a failed job's report fails with a ``computation`` check naming the reason); tables
of the key numbers; the figures drawn in the HTML / PDF renderings; and
the provenance needed to recompute and trace the result.

Units: every length in mm, angle in rad, unless a check's or column's ``unit`` says otherwise
(plots may show µm / µrad, and say so on their axes). Non-finite numbers are ``null``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA_VERSION = "1.0"

CheckStatus = Literal["pass", "fail", "warn", "not_applicable"]
Comparison = Literal["<=", ">=", "within", "is_true", "none"]
Scalar = float | int | bool | str | None


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Check(_Model):
    """One pass/fail judgement.

    ``status`` is ``pass`` / ``fail`` by comparing ``value`` with the threshold
    (``value <= threshold``, ``value >= threshold``, ``lower <= value <= upper`` or
    ``value is true``); ``warn`` marks a finding that does not fail the report;
    ``not_applicable`` means the check could not be evaluated, and ``reason`` says why.
    """

    id: str = Field(description="Stable identifier, e.g. 'global_test'.")
    title: str
    status: CheckStatus
    value: Scalar = Field(None, description="The figure judged (unit in 'unit').")
    unit: str | None = None
    comparison: Comparison = "none"
    threshold: float | None = None
    lower: float | None = None
    upper: float | None = None
    reason: str | None = Field(None, description="Why the status is what it is (always given "
                                                 "for not_applicable, fail and warn).")
    details: dict[str, Scalar] = Field(default_factory=dict,
                                       description="Supporting figures of the check.")
    plots: list[str] = Field(default_factory=list, description="Ids of the figures showing it.")


class Column(_Model):
    key: str
    label: str
    unit: str | None = None


class Table(_Model):
    """A table of the report; ``rows`` map column keys to values."""

    id: str
    title: str
    columns: list[Column]
    rows: list[dict[str, Scalar]]
    total_rows: int = Field(description="Rows in the full data (rows may be a selection).")
    note: str | None = None


class FigureInfo(_Model):
    """A figure of the HTML / PDF rendering (the SVG has ``id = 'plot-' + id``)."""

    id: str
    title: str
    caption: str
    points_shown: int | None = None
    points_total: int | None = None
    subsampled: bool = False


class Verdict(_Model):
    status: Literal["pass", "fail"]
    text: str
    counts: dict[str, int] = Field(description="Checks per status.")
    failed: list[str] = Field(default_factory=list, description="Ids of failed checks.")
    warnings: list[str] = Field(default_factory=list, description="Ids of warned checks.")
    not_applicable: list[str] = Field(default_factory=list)


class Provenance(_Model):
    """Where the result comes from: network, input session, software, version, audit head."""

    network: dict[str, Any] | None = None
    session: dict[str, Any] | None = Field(None, description="id, sha256, operator, measured_at, "
                                                             "uploaded_by.")
    job_id: str | None = None
    software: dict[str, str]
    calibration_version: dict[str, Any] | None = Field(
        None, description="The version used (measurement) or reported (version report).")
    created_version: dict[str, Any] | None = Field(
        None, description="Calibration jobs (JSON report): the version the job created (id, "
                          "number), named when the result is stored.")
    audit: dict[str, Any] | None = Field(
        None, description="Audit chain head (seq, hash) read when the report was built, with "
                          "its signed checkpoint (at, key_id, alg, signature: HMAC-SHA256 "
                          "with the audit key; lvmcal audit-verify --checkpoint checks a "
                          "saved one), or {'available': false, 'reason': ...}.")
    instruments: list[dict[str, Any]] = Field(default_factory=list)
    reference_artefacts: list[dict[str, Any]] = Field(default_factory=list)
    generated_at: str


class VersionState(_Model):
    """A calibration version record's life-cycle state: what a version report prints as its
    'Record state'. Version reports are served with the record's current state."""

    status: str
    state_sha256: str | None = Field(None, description="SHA-256 of '<content>:<status>'.")
    qa_verdict: Literal["pass", "fail"] | None = Field(
        None, description="The verdict recorded with the version (null: not recorded).")
    created_by: str | None = None
    created_at: str | None = None
    approved_by: str | None = None
    approved_at: str | None = None
    meaning: str | None = Field(None, description="What the approval signature means.")
    approval_override: str | None = Field(
        None, description="Written reason for approving a version whose verdict is not pass.")
    activated_by: str | None = None
    activated_at: str | None = None
    activation_override: str | None = Field(
        None, description="Written reason given at the latest activation of a version whose "
                          "verdict is not pass.")
    status_changed_by: str | None = None
    status_changed_at: str | None = None
    status_reason: str | None = None
    as_of: str = Field(description="When this state was read from the record.")


class Report(_Model):
    """A QA report (``report_type`` 'job' for a finished job, 'calibration_version')."""

    schema_version: str = SCHEMA_VERSION
    report_type: Literal["job", "calibration_version"]
    kind: str = Field(description="Job kind, e.g. multilateration.selfcal.")
    title: str
    verdict: Verdict
    checks: list[Check]
    summary: dict[str, Scalar] = Field(default_factory=dict)
    tables: list[Table] = Field(default_factory=list)
    figures: list[FigureInfo] = Field(default_factory=list)
    tolerances: dict[str, Scalar] = Field(default_factory=dict,
                                          description="The thresholds applied (defaults filled).")
    notes: list[str] = Field(default_factory=list)
    provenance: Provenance
    lifecycle: VersionState | None = Field(
        None, description="Version reports: the version record's state (status, approval, "
                          "activation, overrides) when the report was fetched.")
    rendering: dict[str, Scalar] = Field(default_factory=dict,
                                         description="Which renderings exist, timings in s.")
