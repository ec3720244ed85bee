"""Session uploads: one measurement campaign, discriminated by ``kind``.

Array conventions: ``lengths[j][i]`` is target j seen by station i (rows = targets,
columns = stations, in the order of ``stations``); wMPS ``angles[t][p]`` is transmitter t,
plane p (0 or 1) in the order of ``transmitters``. null = no reading.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BeforeValidator,
    Field,
    TypeAdapter,
    ValidationError,
    model_validator,
)
from pydantic_core import PydanticCustomError

from schemas import budgets
from schemas.budgets import LIMITS, MAX_CELLS, MAX_COORDINATE, MAX_ERRORS
from schemas.common import (
    Finite,
    Identifier,
    PositiveFinite,
    SessionMeta,
    Strict,
)

MAX_STATIONS = 64
MAX_TRANSMITTERS = 64
MAX_SCANS = 10_000  # repeated scans of one receiver
# the tables' sizes and the work budgets of each kind: schemas.budgets.LIMITS

_SELFCAL = LIMITS["multilateration.selfcal"]
_MEASURE = LIMITS["multilateration.measure"]
_PLAN = LIMITS["multilateration.plan"]
_ORIENT = LIMITS["wmps.orientation"]
_WMEASURE = LIMITS["wmps.measure"]

#: a coordinate, length or grid bound: finite and within +-MAX_COORDINATE length units (so
#: no product or grid count derived from it overflows)
Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE,
                                    allow_inf_nan=False)]
Vec3 = tuple[Coordinate, Coordinate, Coordinate]
Reading = Coordinate | None  # null = no reading (beam broken, not seen), never a zero
MIN_SIGMA, MAX_SIGMA = 1e-12, 1e6


def _not_tiny(value: float) -> float:
    if value < MIN_SIGMA:
        raise PydanticCustomError("greater_than_equal", "Input should be greater than or equal "
                                  "to {ge} (its inverse square must stay finite)",
                                  {"ge": MIN_SIGMA})
    return value


#: a standard uncertainty: > 0, within 1e-12 .. 1e6 units (its inverse square stays finite)
Sigma = Annotated[float, Field(gt=0, le=MAX_SIGMA, allow_inf_nan=False),
                  AfterValidator(_not_tiny)]
Row = Annotated[list[Reading], Field(max_length=MAX_STATIONS)]


def _fmt(n: float) -> str:
    return f"{n:,.0f}" if n < 1e15 else f"{n:.3g}"


def _at_most(limit: int, reason: str, noun: str, advice: str) -> BeforeValidator:
    """A list of at most ``limit`` items, checked on the input before any item is validated
    (422 ``reason``: the size, the limit and what to do)."""
    def check(value: Any) -> Any:
        if isinstance(value, list) and len(value) > limit:
            raise PydanticCustomError(reason, "{got} {noun}; at most {limit} are accepted in "
                                      "one session: {advice}",
                                      {"got": _fmt(len(value)), "limit": _fmt(limit),
                                       "noun": noun, "advice": advice})
        return value
    return BeforeValidator(check)


def _table(item: Any, limit: int, reason: str, noun: str, advice: str) -> Any:
    """A large list (a table): limited in size, and failing fast: validation stops at its
    first bad item, so millions of bad cells never become millions of pydantic errors
    (:func:`collect_errors` lists and counts them in bounded memory)."""
    return Annotated[list[item], Field(fail_fast=True), _at_most(limit, reason, noun, advice),
                     Field(json_schema_extra={"maxItems": limit})]


def _budget(field: str | None, message: str, label: str | None = None,
            **ctx: Any) -> PydanticCustomError:
    """A ``work_budget_exceeded`` error; ``field`` (appended to the error's location) is
    None when the validator's own location is the field already (``label`` is then the
    message's prefix)."""
    values = {k: _fmt(v) if isinstance(v, (int, float)) else v for k, v in ctx.items()}
    if field is not None:
        values["field"] = field
    return PydanticCustomError("work_budget_exceeded", f"{label or field}: " + message, values)


def _check_cells(cells: int, field: str) -> None:
    if cells > MAX_CELLS:
        raise PydanticCustomError(
            "too_many_cells", "{field}: {got} readings; at most {limit} are accepted in one "
            "session: split the session", {"field": field, "got": _fmt(cells),
                                           "limit": _fmt(MAX_CELLS)})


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
    sigma: Sigma | None = Field(None, description="This station's length noise (k=1).")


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
    nominal_sigma: Sigma = Field(
        100.0, description="Standard uncertainty of each nominal station coordinate, length "
        "units: weighs the nominal's out-of-plane evidence that decides the handedness "
        "(mirror image) of the solution.")
    home_sigma: Sigma | None = Field(
        None, description="The same for the home point (default nominal_sigma).")
    out_of_plane_sign: Literal[-1, 1] | None = Field(
        None, description="Side of the B1-B2-B3 plane of the station farthest from it (321 "
        "frame, +z = (B2-B1) x (B3-B1)), when known otherwise; without it and without a "
        "nominal layout the handedness is undecided and the verdict is not PASS.")


_SPLIT = "split the session into several (one calibration each)"
SelfCalTable = _table(Row, _SELFCAL.max_targets, "too_many_targets", "targets", _SPLIT)


class MultilaterationSelfCalData(Strict):
    stations: list[StationIn] = Field(min_length=1, max_length=MAX_STATIONS)
    lengths: SelfCalTable = Field(
        min_length=1,
        description="Relative interferometer lengths l_ij = |P_j-B_i| - |P_0-B_i|, rows = targets. "
                    "Work budget (docs/limits.md): at most "
                    f"{_SELFCAL.max_targets:,} targets and {_SELFCAL.max_readings:,} readings "
                    f"(relative + absolute; {_SELFCAL.max_readings_without_nominal:,} "
                    "without a nominal for every station).",
    )
    absolute: SelfCalTable | None = Field(
        None, description="Optional ADM absolute distances |P_j - B_i|, same shape as lengths."
    )
    sigma: Sigma = Field(description="Length noise sigma (k=1), length units.")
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
        total, per_target = _check_selfcal_counts(self.lengths, self.absolute, n)
        _check_selfcal_budget(total, per_target, self.options,
                              all(s.nominal is not None for s in self.stations))
        return self


def _check_selfcal_counts(lengths: list[list], absolute: list[list] | None, n: int
                          ) -> tuple[int, list[int]]:
    """Counts that make a self-calibration unsolvable, known at upload (422, not a failed
    job): fewer than 4 stations, a target with fewer than 3 readings, too few targets, or
    fewer readings (relative + absolute) than unknowns 3 m + 3 n - 3 (DESIGN.md section 1).
    Returns (readings, readings of each target)."""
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
    per_target = []
    for j, (row, arow) in enumerate(rows):
        k = sum(v is not None for v in row) + sum(v is not None for v in arow)
        if k < 3:
            raise PydanticCustomError(
                "too_few_readings", "{field}[{row}] has {got} readings; a target needs at "
                "least 3 to be located", {"field": "lengths", "row": j, "got": k})
        total += k
        per_target.append(k)
    unknowns = 3 * m + 3 * n - 3
    if total < unknowns:
        raise PydanticCustomError(
            "under_determined", "{field}: {got} readings for {want} unknowns (3 x {m} targets "
            "+ {p} system parameters): under-determined",
            {"field": "lengths", "got": total, "want": unknowns, "m": m, "p": 3 * n - 3})
    return total, per_target


def _check_selfcal_budget(readings: int, per_target: list[int], options: SelfCalOptionsIn,
                          nominal: bool) -> None:
    """The work budget of a self-calibration (docs/limits.md): readings (the solve and the
    worst case of data snooping, one re-solve per removal), Monte Carlo trials x readings,
    and, with data snooping, the targets tested jointly (local redundancy 1)."""
    if readings > _SELFCAL.max_readings:
        raise _budget("lengths", "{got} readings (relative + absolute) are more than the "
                      "{limit} one self-calibration job may hold (its solve and data "
                      "snooping must finish well inside the job time limit): " + _SPLIT,
                      got=readings, limit=_SELFCAL.max_readings)
    if not nominal and readings > _SELFCAL.max_readings_without_nominal:
        raise _budget("lengths", "{got} readings without a nominal position for every station "
                      "are more than the {limit} one job may hold: without them the engine "
                      "searches for start values (multistart), whose cost grows with the "
                      "readings; give data.stations[].nominal, or split the session",
                      got=readings, limit=_SELFCAL.max_readings_without_nominal)
    trials = options.monte_carlo_trials
    if trials * readings > _SELFCAL.max_trial_readings:
        raise _budget("options.monte_carlo_trials", "{trials} Monte Carlo trials x {got} "
                      "readings = {work} trial readings, more than the {limit} of one job "
                      "(time and memory of the batched trials): use at most {most} trials "
                      "for this session, or split it", trials=trials, got=readings,
                      work=trials * readings, limit=_SELFCAL.max_trial_readings,
                      most=_SELFCAL.max_trial_readings // readings)
    if not options.reject_outliers:
        return
    low, extra = budgets.joint_targets(per_target, readings)
    if low + extra > _SELFCAL.max_joint_targets:
        raise _budget("lengths", "{got} targets may be tested jointly by data snooping: {low} "
                      "with exactly 4 readings (local redundancy 1, every target of a "
                      "4-station network) and {extra} that its removals (at most 10 % of the "
                      "readings) could bring down to 4; at most {limit} can be tested in one "
                      "job: add readings (more stations, absolute distances), split the "
                      "session, or set options.reject_outliers to false", got=low + extra,
                      low=low, extra=extra, limit=_SELFCAL.max_joint_targets)


class ReferencePoint(Strict):
    """A measured point whose true coordinates are known independently (for E_n checks)."""

    index: Annotated[int, Field(ge=0)] = Field(description="Row of the point in the readings.")
    coordinates: Vec3
    uncertainty: Sigma = Field(description="Standard uncertainty per axis, length units.")


VersionNumber = Annotated[int, Field(ge=1, le=2**31 - 1)]
MeasureTable = _table(Row, _MEASURE.max_points, "too_many_points", "points",
                      "split the session into several measurements")


class MultilaterationMeasureData(Strict):
    calibration_version: Literal["active"] | VersionNumber = "active"
    station_ids: list[Identifier] = Field(min_length=1, max_length=MAX_STATIONS,
                                          description="Column order of lengths.")
    lengths: MeasureTable = Field(min_length=1, description=(
        f"Rows = points. At most {_MEASURE.max_points:,} points and "
        f"{_MEASURE.max_readings:,} readings (docs/limits.md)."))
    sigma: Sigma
    point_ids: _table(Identifier, _MEASURE.max_points, "too_many_points", "point ids",
                      "split the session") | None = None
    reference_points: _table(ReferencePoint, 10_000, "too_many_points", "reference points",
                             "split the session") = Field(default_factory=list)

    @model_validator(mode="after")
    def _shapes(self) -> MultilaterationMeasureData:
        _check_rows(self.lengths, len(self.station_ids), "station", "lengths")
        readings = budgets._seen(self.lengths)
        if readings > _MEASURE.max_readings:
            raise _budget("lengths", "{got} readings are more than the {limit} one "
                          "measurement job may hold: split the session into several",
                          got=readings, limit=_MEASURE.max_readings)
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
    step: Annotated[float, Field(gt=0, le=MAX_COORDINATE, allow_inf_nan=False)] = Field(
        description="Grid spacing of the PDOP map, length units. Work budget: at most "
        f"{_PLAN.max_grid_points:,} grid points over all layouts (docs/limits.md).")

    @property
    def grid_points(self) -> float:
        """Points of the PDOP grid (a float: a tiny step may give more than any int64)."""
        n = 1.0
        for a, b in zip(self.min, self.max, strict=True):
            n *= math.floor((b - a) / self.step) + 1.0 if (b - a) / self.step < 1e18 \
                else math.inf
        return n

    @model_validator(mode="after")
    def _order(self) -> Box:
        if any(a >= b for a, b in zip(self.min, self.max, strict=True)):
            raise PydanticCustomError("range", "box min must be below max on every axis", {})
        _check_grid(self.grid_points, 1, field=None)
        return self


def _check_grid(points: float, layouts: int, field: str | None = "volume") -> None:
    if not points * layouts <= _PLAN.max_grid_points:  # also inf
        raise _budget(field, "a PDOP grid of {got} points x {layouts} layout(s) is more "
                      "than the {limit} grid points one planning job may evaluate: use a "
                      "larger volume.step (or fewer alternatives)", label="volume",
                      got=points, layouts=layouts, limit=_PLAN.max_grid_points)


#: the grid of a plan without a volume (11 x 11 x 11 over the targets' bounding box)
DEFAULT_GRID_POINTS = 11 ** 3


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
    targets: _table(Vec3, _PLAN.max_targets, "too_many_targets", "planned targets",
                    "plan with fewer, representative targets") = Field(
        min_length=1, description=f"At most {_PLAN.max_targets:,} targets (docs/limits.md).")
    sigma: Sigma
    absolute_sigma: Sigma | None = Field(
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
        layouts = 1 + len(self.alternatives)
        _check_grid(self.volume.grid_points if self.volume is not None
                    else DEFAULT_GRID_POINTS, layouts)
        names = [self.layout_name] + [a.name for a in self.alternatives]
        for k, name in enumerate(names[1:]):
            if name in names[:k + 1]:
                raise PydanticCustomError(
                    "duplicate", "alternatives[{k}].name {name!r} is already used",
                    {"k": k, "name": name})
        return self


# --- wMPS ----------------------------------------------------------------------------------

Plane = tuple[Coordinate, Coordinate, Coordinate, Coordinate]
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
    sigma: Sigma = Field(description="Standard uncertainty per axis, length units.")


AngleRow = Annotated[list[AnglePair], Field(max_length=MAX_TRANSMITTERS)]
Scans = Annotated[list[AngleRow], Field(fail_fast=True, max_length=MAX_SCANS)]


class ReceiverObservation(Strict):
    id: Identifier
    angles: AngleRow = Field(description="Scan angles per transmitter: [plane 0, plane 1].")
    control_point: ControlPoint | None = None


SigmaPair = tuple[Sigma | None, Sigma | None]


class OrientationReceiver(Strict):
    """A receiver of an orientation session: one scan (``angles``) or repeated scans."""

    id: Identifier
    angles: AngleRow | None = Field(
        None, description="One scan per transmitter: [plane 0, plane 1]. Give this or scans.")
    scans: Scans | None = Field(
        None, min_length=1,
        description="Repeated scans of the receiver standing still: [scan][transmitter]. "
                    "Their circular mean is the observation, with sigma / sqrt(n seen).")
    sigma: Annotated[list[SigmaPair], Field(max_length=MAX_TRANSMITTERS)] | None = Field(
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
    length: Annotated[float, Field(gt=0, le=MAX_COORDINATE, allow_inf_nan=False)]
    sigma: Sigma


class WmpsOrientationData(Strict):
    transmitters: list[TransmitterIn] = Field(min_length=1, max_length=MAX_TRANSMITTERS)
    receivers: _table(OrientationReceiver, _ORIENT.max_receivers, "too_many_receivers",
                      "receivers", "split the session") = Field(
        min_length=1, description=f"At most {_ORIENT.max_receivers:,} receivers and "
        f"{_ORIENT.max_readings:,} plane observations (receivers x transmitters x 2; "
        "repeated scans are averaged into one) (docs/limits.md).")
    scale_bars: _table(ScaleBar, 10_000, "too_many_scale_bars", "scale bars",
                       "split the session") = Field(default_factory=list)
    sigma_angle: Sigma = Field(description="Scan-angle noise of one scan (k=1), "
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
        _check_wmps_readings(self.receivers, _ORIENT.max_readings, "orientation")
        ids = {r.id for r in self.receivers}
        for k, bar in enumerate(self.scale_bars):
            for end in (bar.receiver_a, bar.receiver_b):
                if end not in ids:
                    raise PydanticCustomError("unknown", "scale_bars[{k}] names unknown receiver "
                                              "{r!r}", {"k": k, "r": end})
        return self


def _check_wmps_readings(receivers: list, limit: int, what: str) -> None:
    """Plane observations (receivers x transmitters x 2: repeated scans are averaged into
    one observation per plane before the adjustment) within the budget; every scan cell
    within the session's cells."""
    planes = cells = 0
    for r in receivers:
        scans = getattr(r, "scans", None)
        if scans is not None:
            planes += 2 * len(scans[0])
            cells += sum(2 * len(s) for s in scans)
        else:
            planes += 2 * len(r.angles)
            cells += 2 * len(r.angles)
    _check_cells(cells, "receivers")
    if planes > limit:
        raise _budget("receivers", "{got} plane observations (receivers x transmitters x 2) "
                      "are more than the {limit} one {what} job may hold: split the session",
                      got=planes, limit=limit, what=what)


class ReferenceReceiver(Strict):
    id: Identifier
    position: Vec3 | None = Field(None, description="Known position; null = positioned from "
                                  "its own mean scan angles.")
    scans: Scans = Field(min_length=3, description="Repeated scans: [scan][t].")


class WmpsMeasureData(Strict):
    calibration_version: Literal["active"] | VersionNumber = "active"
    transmitter_ids: list[Identifier] = Field(min_length=1, max_length=MAX_TRANSMITTERS)
    references: _table(ReferenceReceiver, 1000, "too_many_receivers", "reference receivers",
                       "use fewer references") = Field(default_factory=list)
    receivers: _table(ReceiverObservation, _WMEASURE.max_receivers, "too_many_receivers",
                      "receivers", "split the session into several measurements") = Field(
        min_length=1, description=f"At most {_WMEASURE.max_receivers:,} receivers and "
        f"{_WMEASURE.max_readings:,} plane observations (receivers x transmitters x 2) "
        "(docs/limits.md).")
    weighting: Literal["dynamic-nearest", "dynamic-idw", "unweighted", "linear"] = (
        "dynamic-nearest"
    )
    sigma_angle: Sigma | None = Field(
        None, description="Angle noise for unweighted solutions; default from references."
    )
    reference_points: _table(ReferencePoint, 10_000, "too_many_points", "reference points",
                             "split the session") = Field(default_factory=list)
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
        _check_wmps_readings(self.receivers, _WMEASURE.max_readings, "measurement")
        _check_cells(sum(2 * len(s) for ref in self.references for s in ref.scans),
                     "references")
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


CovarianceRow = Annotated[list[Finite], Field(max_length=6 * MAX_TRANSMITTERS)]


class WmpsImportData(Strict):
    transmitters: list[ImportedTransmitter] = Field(min_length=1, max_length=MAX_TRANSMITTERS)
    covariance: Annotated[list[CovarianceRow],
                          Field(fail_fast=True, max_length=6 * MAX_TRANSMITTERS)] | None = Field(
        None, description="Full (6t x 6t) covariance, transmitters in order, rows as in "
                          "transmitters[].covariance; excludes per-transmitter covariances.")
    covariance_dof: Annotated[int, Field(ge=1, le=10**9)] | None = Field(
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


# --- all the errors of an invalid upload, in bounded memory --------------------------------

#: the tables (large lists of a kind's ``data``) that fail fast, and their item types
LARGE_LISTS: dict[str, dict[str, Any]] = {
    "multilateration.selfcal": {"lengths": Row, "absolute": Row},
    "multilateration.measure": {"lengths": Row, "point_ids": Identifier,
                                "reference_points": ReferencePoint},
    "multilateration.plan": {"targets": Vec3},
    "wmps.orientation": {"receivers": OrientationReceiver, "scale_bars": ScaleBar},
    "wmps.measure": {"receivers": ReceiverObservation, "references": ReferenceReceiver,
                     "reference_points": ReferencePoint},
    "wmps.import": {"covariance": CovarianceRow},
}
_CHUNK = 256  # items validated at once: bounds the errors pydantic holds at a time
_ADAPTERS: dict[tuple[str, str], TypeAdapter] = {}


def _items_adapter(kind: str, name: str) -> TypeAdapter:
    key = (kind, name)
    if key not in _ADAPTERS:
        _ADAPTERS[key] = TypeAdapter(list[LARGE_LISTS[kind][name]])
    return _ADAPTERS[key]


def _table_errors(kind: str, name: str, items: list, want: int) -> tuple[list[dict], int]:
    """(the first ``want`` errors of the items of one table, how many errors in all),
    validating ``_CHUNK`` items at a time and materialising only the errors listed."""
    adapter = _items_adapter(kind, name)
    listed: list[dict] = []
    total = 0
    for start in range(0, len(items), _CHUNK):
        try:
            adapter.validate_python(items[start:start + _CHUNK])
        except ValidationError as exc:
            total += exc.error_count()
            if len(listed) < want:
                for e in exc.errors(include_url=False)[:want - len(listed)]:
                    loc = e["loc"]
                    listed.append({**e, "loc": (kind, "data", name, start + loc[0], *loc[1:])})
    return listed, total


def collect_errors(first: list[dict], load: Callable[[], Any],
                   limit: int = MAX_ERRORS) -> tuple[list[dict], int]:
    """(the first ``limit`` errors of an invalid upload, how many it has in all).

    ``first`` are the errors of the validation itself (``ValidationError.errors()``): its
    tables fail fast, so a table contributes only its first bad item. For every table
    named there, its items are validated again in chunks (``load()`` gives the upload as
    a Python object), so all its errors are counted and the first ones listed, in memory
    bounded by a chunk whatever the table holds. Errors inside a receiver's repeated
    scans stay fail-fast: the first bad scan of each receiver is counted.
    """
    out: list[dict] = []
    total = 0
    done: set[str] = set()
    obj: Any = None
    for e in first:
        loc = e.get("loc", ())
        kind = loc[0] if loc else None
        name = loc[2] if len(loc) > 3 and loc[1] == "data" and isinstance(loc[3], int) \
            else None
        if name is not None and name in LARGE_LISTS.get(kind, {}):
            if name in done:
                continue
            if obj is None:
                obj = load()
            items = (obj.get("data") or {}).get(name) if isinstance(obj, dict) and \
                isinstance(obj.get("data"), dict) else None
            if isinstance(items, list):
                done.add(name)
                listed, count = _table_errors(kind, name, items, max(limit - len(out), 0))
                out.extend(listed)
                total += count
                continue
        if len(out) < limit:
            out.append(e)
        total += 1
    return out, total
