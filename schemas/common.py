"""Shared wire types. Every float is finite (NaN / inf rejected); missing readings are null."""

from __future__ import annotations

import unicodedata
from typing import Annotated, Literal

from pydantic import AfterValidator, AwareDatetime, BaseModel, ConfigDict, Field
from pydantic_core import PydanticCustomError

Finite = Annotated[float, Field(allow_inf_nan=False)]
PositiveFinite = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
Reading = Finite | None  # null = no reading (beam broken, not seen), never a zero
Identifier = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:\-]+$")]

#: what free text may not hold: control characters (C0 incl. NUL, DEL, C1) and lone
#: surrogates (no valid UTF-8, PostgreSQL refuses NUL in text); multi-line text may hold
#: tab, line feed and carriage return
_SINGLE_LINE_PATTERN = r"^[^\u0000-\u001f\u007f-\u009f]*$"
_MULTI_LINE_PATTERN = r"^[^\u0000-\u0008\u000b\u000c\u000e-\u001f\u007f-\u009f]*$"


def _text_check(allowed: str):
    def check(value: str) -> str:
        for i, ch in enumerate(value):
            if ch in allowed:
                continue
            cat = unicodedata.category(ch)
            if cat == "Cc" or cat == "Cs":
                raise PydanticCustomError(
                    "control_character", "character {position} is {code}: control "
                    "characters are not accepted in text",
                    {"position": i, "code": f"U+{ord(ch):04X}"})
        return value
    return check


#: one line of free text (names, operators, serials): no control character at all
SingleLine = Annotated[str, AfterValidator(_text_check("")),
                       Field(json_schema_extra={"pattern": _SINGLE_LINE_PATTERN})]
#: free text that may span lines (notes, descriptions): tab, LF and CR allowed
MultiLine = Annotated[str, AfterValidator(_text_check("\t\n\r")),
                      Field(json_schema_extra={"pattern": _MULTI_LINE_PATTERN})]


class Strict(BaseModel):
    """Base of every wire model: unknown fields are an error, floats must be finite."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


LENGTH_UNITS = {"mm": 1.0, "m": 1000.0, "um": 1e-3}
ANGLE_UNITS = {"rad": 1.0, "deg": 3.141592653589793 / 180.0}


class Units(Strict):
    """Units of the numbers in ``data``; the service converts to mm and rad on arrival."""

    length: Literal["mm", "m", "um"] = "mm"
    angle: Literal["rad", "deg"] = "rad"

    @property
    def length_to_mm(self) -> float:
        return LENGTH_UNITS[self.length]

    @property
    def angle_to_rad(self) -> float:
        return ANGLE_UNITS[self.angle]


class Instrument(Strict):
    """An instrument's identity for traceability (station / transmitter / receiver)."""

    id: Identifier
    serial: SingleLine = Field(min_length=1, max_length=100)
    model: SingleLine | None = Field(None, max_length=100)


class ReferenceArtefact(Strict):
    """A reference used in the session (scale bar, control-point set) with its own calibration."""

    id: Identifier
    kind: Literal["scale_bar", "control_points", "reference_length", "other"]
    certificate: SingleLine | None = Field(None, max_length=200,
                                           description="Calibration certificate id.")
    value: Finite | None = Field(None, description="Certified value (e.g. bar length), in units.")
    uncertainty: PositiveFinite | None = Field(
        None, description="Standard uncertainty (k=1) of the value, in units."
    )


class SessionMeta(Strict):
    """What every upload carries besides its data."""

    network_id: Identifier
    units: Units = Units()
    measured_at: AwareDatetime = Field(
        description="When the session was measured, ISO 8601 with its UTC offset (e.g. "
        "2026-12-01T08:00:00Z or +01:00); a time without an offset is refused, not guessed.")
    operator: SingleLine = Field(min_length=1, max_length=200)
    instruments: list[Instrument] = Field(default_factory=list, max_length=1000)
    reference_artefacts: list[ReferenceArtefact] = Field(default_factory=list, max_length=1000)
    notes: MultiLine | None = Field(None, max_length=4000)
