"""Networks: a cell's installation, with the QA tolerances its reports are judged by."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import BaseModel, Field

from schemas.common import Identifier, Instrument, MultiLine, PositiveFinite, SingleLine, Strict


class Tolerances(Strict):
    """Pass/fail thresholds of the QA report (lengths in mm)."""

    max_parameter_sigma: PositiveFinite = Field(0.05, description="Largest station sigma, mm.")
    max_standardised_residual: PositiveFinite | None = Field(
        None, description="Largest |w| accepted; default: Baarda's critical value at alpha."
    )
    max_pdop: PositiveFinite = Field(
        3.0, description="Largest PDOP accepted: for a self-calibration the median PDOP of its "
        "targets (the target set's geometry; 20 random targets of the paper's layout give "
        "2.0-2.6), for a measurement every measured point.")
    mc_ratio_band: PositiveFinite = Field(0.2, description="Accept |MC/linear sigma - 1| below.")
    max_en: PositiveFinite = Field(1.0, description="Largest E_n at reference points.")
    max_rejected_fraction: Annotated[float, Field(ge=0, le=1)] = Field(
        0.05, description="Largest fraction of observations rejected by data snooping.")
    global_test_alpha: Annotated[float, Field(gt=0, lt=0.5)] = 0.05


class NetworkCreate(Strict):
    id: Identifier
    name: SingleLine = Field(min_length=1, max_length=200)
    kind: Literal["multilateration", "wmps"]
    description: MultiLine | None = Field(None, max_length=4000)
    instruments: list[Instrument] = Field(default_factory=list, max_length=1000)
    tolerances: Tolerances = Tolerances()

    model_config = Strict.model_config | {
        "json_schema_extra": {
            "examples": [{
                "id": "cell-7", "name": "Wing assembly cell 7", "kind": "multilateration",
                "instruments": [{"id": "B1", "serial": "LTI-0042"}],
            }]
        }
    }


class NetworkOut(BaseModel):
    id: str
    name: str
    kind: str
    description: str | None
    instruments: list[dict]
    tolerances: dict
    created_by: str
    created_at: datetime
    last_version: int


class NetworkList(BaseModel):
    items: list[NetworkOut]
    next_cursor: str | None = None
