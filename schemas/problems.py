"""RFC 9457 problem details: every 4xx/5xx body, media type application/problem+json."""

from __future__ import annotations

from pydantic import BaseModel, Field


class FieldProblem(BaseModel):
    field: str = Field(description="Dotted path of the offending input, e.g. data.lengths[3][1].")
    reason: str = Field(description="Machine-readable reason, e.g. finite_number, shape.")
    message: str


class Problem(BaseModel):
    type: str = Field("about:blank", description="URI identifying the problem type.")
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    errors: list[FieldProblem] = Field(default_factory=list)
