"""Jobs as the API shows them."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, Field


class JobError(BaseModel):
    reason: str = Field(description="Machine-readable code, e.g. degenerate_geometry.")
    message: str
    field: str | None = None


QaVerdict = Literal["pass", "fail"]


class CreatedVersion(BaseModel):
    """The calibration version a calibration job created."""

    id: str
    number: int
    qa_verdict: QaVerdict | None = Field(description="The version's QA verdict (the job's).")
    href: str


class JobOut(BaseModel):
    id: str
    network_id: str
    session_id: str
    kind: str
    status: Literal["queued", "running", "succeeded", "failed"]
    attempts: int
    created_by: str
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    duration_s: float | None
    error: JobError | None
    calibration_version_id: str | None = Field(
        None, description="Measurement: the calibration version used. Calibration jobs use "
        "none; they name the version they created in created_version."
    )
    created_version: CreatedVersion | None = Field(
        None, description="Calibration jobs: the version this job created (once stored).")
    qa_verdict: QaVerdict | None = Field(
        None, description="Verdict of the job's QA report: 'fail' for a failed job (its "
        "report explains the failure), null while the job is not finished.")
    report: Literal["pending", "ready", "failed"] | None = Field(
        None, description="The job's HTML / PDF documents (and its version's report): "
        "rendered after the job succeeded; 'failed' is retried. The JSON report with the "
        "verdict is there as soon as the job succeeded. Null while not succeeded.")
    links: dict[str, str]


class SessionAccepted(BaseModel):
    session_id: str
    sha256: str
    job: JobOut


class JobResultOut(BaseModel):
    job_id: str
    kind: str
    qa_verdict: QaVerdict | None = Field(None, description="Verdict of the job's QA report.")
    summary: dict[str, Any]
    result: dict[str, Any]
    calibration_version: dict[str, Any] | None = None


class JobList(BaseModel):
    """A page of jobs, newest first."""

    items: list[JobOut]
    next_cursor: str | None = Field(None, description="Pass as ?cursor= for the next page "
                                    "(null: this is the last page).")

