"""Session uploads: one measurement campaign, discriminated by ``kind``.

Array conventions: ``lengths[j][i]`` is target j seen by station i (rows = targets,
columns = stations, in the order of ``stations``); wMPS ``angles[t][p]`` is transmitter t,
plane p (0 or 1) in the order of ``transmitters``. null = no reading.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator
from pydantic_core import PydanticCustomError

from schemas.common import (
    Finite,
    Identifier,
    PositiveFinite,
    Reading,
    SessionMeta,
    Strict,
    Vec3,
)

MAX_TARGETS = 200_000
MAX_STATIONS = 64


def _check_rows(rows: list[list] | None, width: int, what: str, field: str) -> None:
    """Every row of a readings table has exactly ``width`` entries."""
    if rows is None:
        return
    for j, row in enumerate(rows):
        if len(row) != width:
            raise PydanticCustomError(
                "shape",
                "{field}[{row}] has {got} values, expected {want} (one per {what})",
                {"field": field, "row": j, "got": len(row), "want": width, "what": what},
            )


def _unique_ids(ids: list[str], field: str) -> None:
    seen: set[str] = set()
    for k, i in enumerate(ids):
        if i in seen:
            raise PydanticCustomError(
                "duplicate", "{field}[{index}].id {id!r} is repeated",
                {"field": field, "index": k, "id": i},
            )
        seen.add(i)


# --- multilateration ---------------------------------------------------------------------


class StationIn(Strict):
    id: Identifier
    nominal: Vec3 | None = Field(None, description="Nominal position (start value), length units.")
    sigma: PositiveFinite | None = Field(None, description="This station's length noise (k=1).")


class SelfCalOptionsIn(Strict):
    datum: Literal["321", "free"] = Field("321", description="3-2-1 (B1 origin, B2 on +x, B3 "
                                          "in xy) or free network (inner constraints).")
    robust: Literal["none", "huber"] = "none"
    reject_outliers: bool = True
    alpha: Annotated[float, Field(gt=0, lt=0.5)] = Field(0.001, description="Data-snooping level.")
    monte_carlo_trials: Annotated[int, Field(ge=0, le=20_000)] = 0
    max_iterations: Annotated[int, Field(ge=1, le=500)] = 100
    seed: Annotated[int, Field(ge=0, lt=2**63)] | None = Field(
        None, description="Random seed of restarts and Monte Carlo; default: derived from the "
        "session's SHA-256, so the same upload always gives the same bytes.")
    nominal_sigma: PositiveFinite = Field(
        100.0, description="Standard uncertainty of each nominal station coordinate, length "
        "units: weighs the nominal's out-of-plane evidence that decides the handedness "
        "(mirror image) of the solution.")
    home_sigma: PositiveFinite | None = Field(
        None, description="The same for the home point (default nominal_sigma).")
    out_of_plane_sign: Literal[-1, 1] | None = Field(
        None, description="Side of the B1-B2-B3 plane of the station farthest from it (321 "
        "frame, +z = (B2-B1) x (B3-B1)), when known otherwise; without it and without a "
        "nominal layout the handedness is undecided and the verdict is not PASS.")


class MultilaterationSelfCalData(Strict):
    stations: list[StationIn] = Field(min_length=1, max_length=MAX_STATIONS)
    lengths: list[list[Reading]] = Field(
        min_length=1, max_length=MAX_TARGETS,
        description="Relative interferometer lengths l_ij = |P_j-B_i| - |P_0-B_i|, rows = targets.",
    )
    absolute: list[list[Reading]] | None = Field(
        None, description="Optional ADM absolute distances |P_j - B_i|, same shape as lengths."
    )
    sigma: PositiveFinite = Field(description="Length noise sigma (k=1), length units.")
    home: Vec3 | None = Field(None, description="Approximate home point P_0 (start value, "
                              "frame of the nominal stations), length units.")
    options: SelfCalOptionsIn = SelfCalOptionsIn()

    @model_validator(mode="after")
    def _shapes(self) -> MultilaterationSelfCalData:
        n = len(self.stations)
        _unique_ids([s.id for s in self.stations], "stations")
        _check_rows(self.lengths, n, "station", "lengths")
        _check_rows(self.absolute, n, "station", "absolute")
        if self.absolute is not None and len(self.absolute) != len(self.lengths):
            raise PydanticCustomError(
                "shape", "absolute has {got} rows, lengths has {want}",
                {"got": len(self.absolute), "want": len(self.lengths)},
            )
        _check_selfcal_counts(self.lengths, self.absolute, n)
        return self


def _check_selfcal_counts(lengths: list[list], absolute: list[list] | None, n: int) -> None:
    """Counts that make a self-calibration unsolvable, known at upload (422, not a failed
    job): fewer than 4 stations, a target with fewer than 3 readings, too few targets, or
    fewer readings (relative + absolute) than unknowns 3 m + 3 n - 3 (DESIGN.md section 1)."""
    if n < 4:
        raise PydanticCustomError(
            "too_few_stations", "{field}: a self-calibration needs at least 4 stations "
            "(3-2-1 datum, Takatsuji), got {got}", {"field": "stations", "got": n})
    m = len(lengths)
    min_targets = -(-(3 * n - 3) // (n - 3))
    if m < min_targets:
        raise PydanticCustomError(
            "too_few_targets", "{field}: {n} stations need at least {want} targets "
            "(n m >= 3 m + 3 n - 3), got {got}",
            {"field": "lengths", "n": n, "want": min_targets, "got": m})
    rows = zip(lengths, absolute, strict=True) if absolute is not None else \
        ((row, ()) for row in lengths)
    total = 0
    for j, (row, arow) in enumerate(rows):
        k = sum(v is not None for v in row) + sum(v is not None for v in arow)
        if k < 3:
            raise PydanticCustomError(
                "too_few_readings", "{field}[{row}] has {got} readings; a target needs at "
                "least 3 to be located", {"field": "lengths", "row": j, "got": k})
        total += k
    unknowns = 3 * m + 3 * n - 3
    if total < unknowns:
        raise PydanticCustomError(
            "under_determined", "{field}: {got} readings for {want} unknowns (3 x {m} targets "
            "+ {p} system parameters): under-determined",
            {"field": "lengths", "got": total, "want": unknowns, "m": m, "p": 3 * n - 3})


class ReferencePoint(Strict):
    """A measured point whose true coordinates are known independently (for E_n checks)."""

    index: Annotated[int, Field(ge=0)] = Field(description="Row of the point in the readings.")
    coordinates: Vec3
    uncertainty: PositiveFinite = Field(description="Standard uncertainty per axis, length units.")


class MultilaterationMeasureData(Strict):
    calibration_version: Literal["active"] | Annotated[int, Field(ge=1)] = "active"
    station_ids: list[Identifier] = Field(min_length=1, max_length=MAX_STATIONS,
                                          description="Column order of lengths.")
    lengths: list[list[Reading]] = Field(min_length=1, max_length=1_000_000)
    sigma: PositiveFinite
    point_ids: list[Identifier] | None = None
    reference_points: list[ReferencePoint] = Field(default_factory=list, max_length=10_000)

    @model_validator(mode="after")
    def _shapes(self) -> MultilaterationMeasureData:
        _check_rows(self.lengths, len(self.station_ids), "station", "lengths")
        if self.point_ids is not None and len(self.point_ids) != len(self.lengths):
            raise PydanticCustomError("shape", "point_ids has {got} ids for {want} rows",
                                      {"got": len(self.point_ids), "want": len(self.lengths)})
        for r in self.reference_points:
            if r.index >= len(self.lengths):
                raise PydanticCustomError("range", "reference_points index {i} >= {m} rows",
                                          {"i": r.index, "m": len(self.lengths)})
        return self


class Box(Strict):
    min: Vec3
    max: Vec3
    step: PositiveFinite = Field(description="Grid spacing of the PDOP map, length units.")

    @model_validator(mode="after")
    def _order(self) -> Box:
        if any(a >= b for a, b in zip(self.min, self.max, strict=True)):
            raise PydanticCustomError("range", "box min must be below max on every axis", {})
        n = 1
        for a, b in zip(self.min, self.max, strict=True):
            n *= int((b - a) / self.step) + 1
        if n > 2_000_000:
            raise PydanticCustomError("range", "PDOP grid of {n} points is too large (max 2e6)",
                                      {"n": n})
        return self


def _require_nominals(stations: list[StationIn], field: str) -> None:
    _unique_ids([s.id for s in stations], field)
    for k, s in enumerate(stations):
        if s.nominal is None:
            raise PydanticCustomError("missing", "{field}[{k}].nominal is required to plan",
                                      {"field": field, "k": k})


LayoutName = Annotated[str, Field(min_length=1, max_length=80, pattern=r"^\S(.*\S)?$")]


class PlanLayout(Strict):
    """An alternative layout, planned with the same targets, noise, datum and working
    volume as the main one and compared with it side by side."""

    name: LayoutName
    stations: list[StationIn] = Field(min_length=4, max_length=MAX_STATIONS)
    home: Vec3 | None = Field(None, description="Planned home point P_0 (default: the "
                              "targets' centroid), length units.")

    @model_validator(mode="after")
    def _nominals(self) -> PlanLayout:
        _require_nominals(self.stations, "stations")
        return self


class MultilaterationPlanData(Strict):
    layout_name: LayoutName = Field("planned", description="Name of the main layout in the "
                                    "comparison with the alternatives.")
    stations: list[StationIn] = Field(min_length=1, max_length=MAX_STATIONS)
    targets: list[Vec3] = Field(min_length=1, max_length=MAX_TARGETS)
    sigma: PositiveFinite
    absolute_sigma: PositiveFinite | None = Field(
        None, description="Plan ADM absolute distances with this sigma as well (k=1).")
    home: Vec3 | None = Field(None, description="Planned home point P_0 (default: the "
                              "targets' centroid), length units.")
    datum: Literal["321", "free"] = "321"
    volume: Box | None = None
    pdop_threshold: PositiveFinite = 1.5275
    alternatives: list[PlanLayout] = Field(
        default_factory=list, max_length=16,
        description="Other layouts to plan with the same targets, noise and volume; the "
                    "result then holds a side-by-side comparison.")

    @model_validator(mode="after")
    def _nominals(self) -> MultilaterationPlanData:
        _require_nominals(self.stations, "stations")
        names = [self.layout_name] + [a.name for a in self.alternatives]
        for k, name in enumerate(names[1:]):
            if name in names[:k + 1]:
                raise PydanticCustomError(
                    "duplicate", "alternatives[{k}].name {name!r} is already used",
                    {"k": k, "name": name})
        return self


# --- wMPS ----------------------------------------------------------------------------------

Plane = tuple[Finite, Finite, Finite, Finite]
AnglePair = tuple[Reading, Reading]


class Pose(Strict):
    """Global -> transmitter: p = R X + T, R from a rotation vector (angle units)."""

    rotation_vector: Vec3
    translation: Vec3


class TransmitterIn(Strict):
    id: Identifier
    planes: tuple[Plane, Plane] = Field(description="(a, b, c, d) of both fans at scan angle 0.")
    nominal_pose: Pose | None = None


class ControlPoint(Strict):
    coordinates: Vec3
    sigma: PositiveFinite = Field(description="Standard uncertainty per axis, length units.")


class ReceiverObservation(Strict):
    id: Identifier
    angles: list[AnglePair] = Field(description="Scan angles per transmitter: [plane 0, plane 1].")
    control_point: ControlPoint | None = None


SigmaPair = tuple[PositiveFinite | None, PositiveFinite | None]


class OrientationReceiver(Strict):
    """A receiver of an orientation session: one scan (``angles``) or repeated scans."""

    id: Identifier
    angles: list[AnglePair] | None = Field(
        None, description="One scan per transmitter: [plane 0, plane 1]. Give this or scans.")
    scans: list[list[AnglePair]] | None = Field(
        None, min_length=1, max_length=10_000,
        description="Repeated scans of the receiver standing still: [scan][transmitter]. "
                    "Their circular mean is the observation, with sigma / sqrt(n seen).")
    sigma: list[SigmaPair] | None = Field(
        None, description="Per transmitter and plane: the angle noise of one scan (k=1, "
                          "angle units), overriding data.sigma_angle; null = the default.")
    control_point: ControlPoint | None = None

    @model_validator(mode="after")
    def _one_of(self) -> OrientationReceiver:
        if (self.angles is None) == (self.scans is None):
            raise PydanticCustomError("missing", "receiver {id!r}: give either angles or "
                                      "scans", {"id": self.id})
        return self


class ScaleBar(Strict):
    receiver_a: Identifier
    receiver_b: Identifier
    length: PositiveFinite
    sigma: PositiveFinite


class WmpsOrientationData(Strict):
    transmitters: list[TransmitterIn] = Field(min_length=1, max_length=64)
    receivers: list[OrientationReceiver] = Field(min_length=1, max_length=MAX_TARGETS)
    scale_bars: list[ScaleBar] = Field(default_factory=list, max_length=10_000)
    sigma_angle: PositiveFinite = Field(description="Scan-angle noise of one scan (k=1), "
                                        "angle units; receivers[].sigma overrides it.")
    alpha: Annotated[float, Field(gt=0, lt=0.5)] = 0.001

    @model_validator(mode="after")
    def _shapes(self) -> WmpsOrientationData:
        _unique_ids([t.id for t in self.transmitters], "transmitters")
        _unique_ids([r.id for r in self.receivers], "receivers")
        t = len(self.transmitters)
        _check_rows([r.angles for r in self.receivers if r.angles is not None], t,
                    "transmitter", "receivers[].angles")
        _check_rows([r.sigma for r in self.receivers if r.sigma is not None], t,
                    "transmitter", "receivers[].sigma")
        for r in self.receivers:
            _check_rows(r.scans, t, "transmitter", f"receivers[{r.id}].scans")
        ids = {r.id for r in self.receivers}
        for k, bar in enumerate(self.scale_bars):
            for end in (bar.receiver_a, bar.receiver_b):
                if end not in ids:
                    raise PydanticCustomError("unknown", "scale_bars[{k}] names unknown receiver "
                                              "{r!r}", {"k": k, "r": end})
        return self


class ReferenceReceiver(Strict):
    id: Identifier
    position: Vec3 | None = Field(None, description="Known position; null = positioned from "
                                  "its own mean scan angles.")
    scans: list[list[AnglePair]] = Field(min_length=3, description="Repeated scans: [scan][t].")


class WmpsMeasureData(Strict):
    calibration_version: Literal["active"] | Annotated[int, Field(ge=1)] = "active"
    transmitter_ids: list[Identifier] = Field(min_length=1, max_length=64)
    references: list[ReferenceReceiver] = Field(default_factory=list, max_length=1000)
    receivers: list[ReceiverObservation] = Field(min_length=1, max_length=1_000_000)
    weighting: Literal["dynamic-nearest", "dynamic-idw", "unweighted", "linear"] = (
        "dynamic-nearest"
    )
    sigma_angle: PositiveFinite | None = Field(
        None, description="Angle noise for unweighted solutions; default from references."
    )
    reference_points: list[ReferencePoint] = Field(default_factory=list, max_length=10_000)
    reject_planes: bool = Field(True, description="Reject the plane with the largest |w| "
                                "above the critical value and re-solve (points with >= 5 "
                                "planes); false = test and flag only.")
    alpha: Annotated[float, Field(gt=0, lt=0.5)] = Field(
        0.001, description="Level of the per-plane w-test (Student-t with the dof of the "
                           "estimated sigmas).")
    sigma_growth_per_m: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)] = Field(
        0.0, description="Relative standard uncertainty added to a reference's sigma per "
                         "metre of distance from it (model term of the weights' uncertainty; "
                         "0 = sigma field constant around each reference).")

    @model_validator(mode="after")
    def _shapes(self) -> WmpsMeasureData:
        t = len(self.transmitter_ids)
        _check_rows([r.angles for r in self.receivers], t, "transmitter", "receivers[].angles")
        for k, ref in enumerate(self.references):
            _check_rows(ref.scans, t, "transmitter", f"references[{k}].scans")
        if self.weighting.startswith("dynamic") and not self.references:
            raise PydanticCustomError("missing", "dynamic weighting needs reference receivers", {})
        if len({r.position is None for r in self.references}) > 1:
            raise PydanticCustomError("mixed", "give every reference position or none", {})
        _unique_ids([r.id for r in self.receivers], "receivers")
        return self


class ImportedPose(Strict):
    """Global -> transmitter, p = R X + T: R as a rotation vector or a 3x3 matrix."""

    rotation_vector: Vec3 | None = Field(None, description="Angle units.")
    rotation_matrix: tuple[Vec3, Vec3, Vec3] | None = Field(None, description="Rows of R.")
    translation: Vec3 = Field(description="T, length units.")

    @model_validator(mode="after")
    def _one_of(self) -> ImportedPose:
        if (self.rotation_vector is None) == (self.rotation_matrix is None):
            raise PydanticCustomError("missing", "give rotation_vector or rotation_matrix", {})
        return self


Row6 = tuple[Finite, Finite, Finite, Finite, Finite, Finite]


class ImportedTransmitter(Strict):
    id: Identifier
    planes: tuple[Plane, Plane] = Field(description="(a, b, c, d) of both fans at scan angle 0.")
    pose: ImportedPose
    covariance: tuple[Row6, Row6, Row6, Row6, Row6, Row6] | None = Field(
        None, description="6x6 covariance of (rot_x, rot_y, rot_z, T_x, T_y, T_z): a left "
                          "rotation vector (R = Exp(delta) R_hat, angle units) and T (length "
                          "units).")


class CalibrationSource(Strict):
    vendor: Annotated[str, Field(min_length=1, max_length=200)]
    certificate_id: Annotated[str, Field(min_length=1, max_length=200)]
    calibrated_at: str | None = Field(None, max_length=64)
    note: str | None = Field(None, max_length=2000)


class WmpsImportData(Strict):
    transmitters: list[ImportedTransmitter] = Field(min_length=1, max_length=64)
    covariance: list[list[Finite]] | None = Field(
        None, description="Full (6t x 6t) covariance, transmitters in order, rows as in "
                          "transmitters[].covariance; excludes per-transmitter covariances.")
    covariance_dof: Annotated[int, Field(ge=1)] | None = Field(
        None, description="Degrees of freedom of the covariance (null = taken as known).")
    source: CalibrationSource
    datum: Annotated[str, Field(min_length=1, max_length=500)] = "vendor calibration frame"

    @model_validator(mode="after")
    def _shapes(self) -> WmpsImportData:
        _unique_ids([t.id for t in self.transmitters], "transmitters")
        n = 6 * len(self.transmitters)
        if self.covariance is not None:
            if any(t.covariance is not None for t in self.transmitters):
                raise PydanticCustomError("mixed", "give the full covariance or per-"
                                          "transmitter covariances, not both", {})
            _check_rows(self.covariance, n, "pose parameter", "covariance")
            if len(self.covariance) != n:
                raise PydanticCustomError("shape", "covariance has {got} rows, expected {want}",
                                          {"got": len(self.covariance), "want": n})
        return self


# --- envelopes -----------------------------------------------------------------------------


class MultilaterationSelfCalSession(SessionMeta):
    kind: Literal["multilateration.selfcal"]
    data: MultilaterationSelfCalData


class MultilaterationMeasureSession(SessionMeta):
    kind: Literal["multilateration.measure"]
    data: MultilaterationMeasureData


class MultilaterationPlanSession(SessionMeta):
    kind: Literal["multilateration.plan"]
    data: MultilaterationPlanData


class WmpsOrientationSession(SessionMeta):
    kind: Literal["wmps.orientation"]
    data: WmpsOrientationData


class WmpsMeasureSession(SessionMeta):
    kind: Literal["wmps.measure"]
    data: WmpsMeasureData


class WmpsImportSession(SessionMeta):
    kind: Literal["wmps.import"]
    data: WmpsImportData


SessionUpload = Annotated[
    MultilaterationSelfCalSession
    | MultilaterationMeasureSession
    | MultilaterationPlanSession
    | WmpsOrientationSession
    | WmpsMeasureSession
    | WmpsImportSession,
    Field(discriminator="kind"),
]

SESSION_KINDS = {
    "multilateration.selfcal": "multilateration",
    "multilateration.measure": "multilateration",
    "multilateration.plan": "multilateration",
    "wmps.orientation": "wmps",
    "wmps.measure": "wmps",
    "wmps.import": "wmps",
}
