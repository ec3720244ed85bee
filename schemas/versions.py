"""Calibration versions, their life cycle, diffs, drift and the audit log as the API shows them."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, StringConstraints

from schemas.common import MultiLine, Strict

VersionStatus = Literal["candidate", "approved", "active", "superseded", "rejected", "retired"]
QaVerdict = Literal["pass", "fail"]


class VersionSummary(BaseModel):
    """A version without its parameters and covariance (list items, transitions)."""

    id: str
    network_id: str
    number: int
    status: VersionStatus
    kind: str
    job_id: str | None
    content_sha256: str = Field(description="SHA-256 of the version's immutable content.")
    state_sha256: str = Field(
        description="SHA-256 of '<content_sha256>:<status>'; the ETag and audit before/after.")
    variance_factor: float | None
    dof: int | None
    qa_verdict: QaVerdict | None = Field(
        None, description="The producing job's QA verdict, fixed at creation (the job report "
        "and the version report show it). null: not recorded. Approving or activating a "
        "version whose verdict is not 'pass' needs an override.")
    created_by: str
    created_at: datetime
    reviewed_by: str | None = Field(None, description="Approver (never the creator).")
    reviewed_at: datetime | None = None
    review_meaning: str | None = Field(None, description="What the approval signature means.")
    review_override: str | None = Field(
        None, description="The approver's written reason for approving a version whose QA "
        "verdict is not pass (null: no override was needed).")
    activated_by: str | None = None
    activated_at: datetime | None = None
    activation_override: str | None = Field(
        None, description="The written reason given at the latest activation of a version "
        "whose QA verdict is not pass (null: no override was needed).")
    status_changed_by: str | None = None
    status_changed_at: datetime | None = None
    status_reason: str | None = None
    links: dict[str, str]


class CovarianceInfo(BaseModel):
    shape: list[int]
    dtype: str = Field(description="numpy dtype string of the stored bytes ('<f8').")
    sha256: str = Field(description="SHA-256 of the stored little-endian bytes.")


class VersionOut(VersionSummary):
    """A version with everything but the covariance matrix (GET .../covariance has it)."""

    report: Literal["pending", "ready", "failed"] | None = Field(
        None, description="The version's documents (JSON / HTML / PDF report): rendered "
        "right after its job succeeded; 409 report_pending with Retry-After until ready.")

    parameters: dict[str, Any]
    parameter_names: list[str]
    datum: dict[str, Any]
    residual_stats: dict[str, Any]
    inputs: list[dict[str, Any]] = Field(description="Input sessions: session_id and sha256.")
    solver: dict[str, Any] = Field(description="Solver name, settings, software version.")
    qa: dict[str, Any] | None = Field(
        None, description="The producing job's QA as recorded with the version: verdict, "
        "checks and tolerances (schema_version of the QA report).")
    covariance: CovarianceInfo


class VersionList(BaseModel):
    items: list[VersionSummary]
    next_cursor: str | None = Field(None, description="Pass as ?cursor= for the next page.")


class CovarianceOut(CovarianceInfo):
    parameter_names: list[str] = Field(description="Row / column order of the matrix.")
    matrix: list[list[float]]


OVERRIDE_MIN_LENGTH = 20


class Override(Strict):
    """A reviewer's written decision to approve / activate a version whose QA verdict is
    not pass; recorded on the version, in the audit event and on the version report."""

    reason: Annotated[MultiLine, StringConstraints(strip_whitespace=True)] = Field(
        min_length=OVERRIDE_MIN_LENGTH, max_length=2000, examples=[
        "max PDOP 3.1 over targets near the floor only; station sigmas 15 um, within the "
        "cell's 50 um budget"])


class ApproveBody(Strict):
    """An approval signature: its meaning is recorded with the approver's name and time."""

    meaning: MultiLine = Field(min_length=3, max_length=2000, examples=[
        "reviewed residuals and uncertainties; approved for production use"])
    override: Override | None = Field(
        None, description="Required when the version's QA verdict is not pass (otherwise "
        "409 verdict_not_pass); refused when it passed (422 override_not_needed).")


class ReasonBody(Strict):
    """Why a version is rejected or retired."""

    reason: MultiLine = Field(min_length=3, max_length=2000,
                              examples=["station B3 was bumped during the session"])


class ActivateBody(Strict):
    reason: MultiLine | None = Field(None, max_length=2000,
                                     examples=["new shift calibration"])
    override: Override | None = Field(
        None, description="Required when the version's QA verdict is not pass (otherwise "
        "409 verdict_not_pass); refused when it passed (422 override_not_needed).")


class TransitionOut(BaseModel):
    version: VersionSummary
    superseded: VersionSummary | None = Field(
        None, description="Activation: the previously active version, now superseded.")


#: the Welch-Satterthwaite dof of a change's covariance (diff, drift)
DofVariance = Annotated[float | None, Field(
    description="Welch-Satterthwaite dof of the combined covariance's estimated variance "
    "factors (null: infinite, a-priori covariances); the test uses F(dof, dof_variance) "
    "(Student t for one component), chi-square when null.")]


class VersionRef(BaseModel):
    number: int
    id: str
    status: VersionStatus
    kind: str
    created_at: datetime
    content_sha256: str
    variance_factor: float | None
    dof: int | None


class ParameterChange(BaseModel):
    station: str
    component: str
    name: str | None = Field(description="Parameter name; null when fixed by the datum in both.")
    value_from: float | None
    value_to: float | None
    change: float | None = Field(description="value_to - value_from (rotations: the left "
                                 "perturbation log(R_to R_from^T), rad).")
    u_from: float
    u_to: float
    u_change: float | None = Field(description="sqrt(var_from + var_to).")
    z: float | None = Field(description="change / u_change; null for datum-fixed components.")
    fixed: bool
    dof_variance: DofVariance = None
    critical_value: float | None = Field(
        None, description="|z| above which the change is significant: Student t at "
        "dof_variance and alpha_per_parameter (normal when dof_variance is null).")
    significant: bool


class StationChange(BaseModel):
    station: str
    tested: bool = Field(description="False for per-session points (home point P0).")
    components: list[str]
    change: list[float | None]
    u_change: list[float | None]
    mahalanobis: float = Field(description="d^T (C_from + C_to)^-1 d over estimated components.")
    dof: int
    dof_variance: DofVariance = None
    p_value: float | None
    critical_value: float | None
    significant: bool
    distance: float | None = None
    u_distance: float | None = Field(None, description="Standard uncertainty along d.")


class GlobalTest(BaseModel):
    statistic: float
    dof: int
    dof_variance: DofVariance = None
    critical_value: float
    p_value: float
    alpha: float
    significant: bool


class DiffOut(BaseModel):
    network_id: str
    from_: VersionRef = Field(alias="from")
    to: VersionRef
    alpha: float
    correction: Literal["bonferroni", "none"]
    alpha_per_station: float
    alpha_per_parameter: float
    z_critical: float = Field(description="Normal critical |z| at alpha_per_parameter (infinite "
                              "dof); each parameter's own, at its dof, is its critical_value.")
    stations_tested: int
    flagged_stations: list[str]
    drift_detected: bool
    global_test: GlobalTest | None
    parameters: list[ParameterChange]
    stations: list[StationChange]
    notes: list[str]

    model_config = {"populate_by_name": True}


class DriftPoint(BaseModel):
    number: int
    status: VersionStatus
    created_at: datetime
    change: list[float | None]
    u_change: list[float | None]
    distance: float | None
    u_distance: float | None
    mahalanobis: float
    dof: int
    dof_variance: DofVariance = None
    p_value: float | None
    significant: bool


class StationDrift(BaseModel):
    station: str
    points: list[DriftPoint]
    drift_detected: bool


class DriftOut(BaseModel):
    network_id: str
    alpha: float
    correction: Literal["bonferroni", "none"]
    reference: VersionRef | None = Field(description="The first version: changes are from it.")
    versions: list[VersionRef]
    stations: list[StationDrift]


class DriftStep(BaseModel):
    """One station's change from a version to the next one, tested as in the diff."""

    from_: int = Field(alias="from")
    to: int
    components: list[str]
    change: list[float | None] = Field(description="Change per component (mm; rotations rad).")
    u_change: list[float | None]
    distance: float | None = Field(description="|change| of the position, mm.")
    u_distance: float | None = Field(description="Standard uncertainty along the change, mm.")
    mahalanobis: float
    dof: int
    dof_variance: DofVariance = None
    critical_value: float | None = Field(description="Critical value of mahalanobis at the "
                                         "pair's per-station alpha.")
    p_value: float | None
    significant: bool

    model_config = {"populate_by_name": True}


class StationSteps(BaseModel):
    station: str
    steps: list[DriftStep]
    drift_detected: bool = Field(description="Significant in some pair (no correction across "
                                 "pairs: over n pairs up to n alpha for an unchanged station).")


class DriftPair(BaseModel):
    from_: int = Field(alias="from")
    to: int
    notes: list[str]

    model_config = {"populate_by_name": True}


class ConsecutiveDriftOut(BaseModel):
    network_id: str
    alpha: float
    correction: Literal["bonferroni", "none"]
    kind: str | None = Field(description="The kind of the newest version; only versions of it "
                             "are compared.")
    last: int = Field(description="At most this many newest versions were compared.")
    skipped_statuses: list[VersionStatus] = Field(description="Versions left out.")
    versions: list[VersionRef]
    pairs: list[DriftPair]
    stations: list[StationSteps]


class AuditEventOut(BaseModel):
    seq: int
    at: datetime
    actor: str
    action: str
    subject_type: str
    subject_id: str
    network_id: str | None
    before_sha256: str | None
    after_sha256: str | None
    details: dict[str, Any]
    prev_hash: str
    hash: str


class AuditEventList(BaseModel):
    items: list[AuditEventOut]
    next_cursor: str | None = None


class AuditVerification(BaseModel):
    valid: bool
    events: int
    head_hash: str
    problems: list[str]
    versions_checked: int | None = Field(
        None, description="With ?versions=true: calibration versions re-hashed.")
