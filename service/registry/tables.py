"""Results as tables: the measured points of a job and the station parameters of a
calibration version, as CSV a spreadsheet or a tracker's software reads.

Pure functions of what the service stores (a job's result payload, a version's fields); no
database. The values are those of the JSON result and of the version, written so that they
round-trip (``repr`` of the float: the shortest text that reads back as the same double).

CSV conventions (both tables): UTF-8 without BOM, ``,`` between fields, ``.`` as decimal
point, CRLF line ends (RFC 4180), the first row is the column names, no comment lines. Units
are in the column names (``x_mm``, ``u_x_mm``, ``cov_xy_mm2``, ``u_rot_x_rad``). An empty
cell is a value that does not exist (a point that was not solved, a coordinate fixed by the
datum); ``inf`` is an infinite number of degrees of freedom (an a-priori covariance).

Uncertainties (docs/DESIGN.md, "Coverage convention"): ``u_*`` are standard uncertainties,
the square roots of the covariance diagonal; ``U95_*`` the expanded uncertainties of one
coordinate at 95 % (Student t at the coordinate's dof); ``radius95_mm`` the largest
semi-axis of the point's 95 % ellipsoid (k_3d^2 = 3 F(0.95; 3, dof)).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from metrology.adjustment.coverage import (
    PROBABILITY,
    coverage_dof,
    coverage_factor,
    region_radius,
)
from service.reports.checks.tables import transmitter_centre_cov

#: the job kinds whose results carry points, and what the points are
POINT_KINDS = {"multilateration.measure": "measured points",
               "wmps.measure": "positioned receivers",
               "multilateration.selfcal": "self-calibration targets",
               "wmps.orientation": "receivers of the orientation bundle adjustment"}

_AXES = "xyz"


class NoPoints(ValueError):
    """The job kind has no measured points (a plan, an import)."""


# ----------------------------------------------------------------------------- points
@dataclass(frozen=True)
class MeasuredPoint:
    """One point of a result, in mm (covariance mm^2); None = not available."""

    row: int  # 1-based row of the session's table
    point_id: str | None
    status: str  # "ok" or why the point has no (valid) coordinates
    xyz: tuple[float, float, float] | None
    covariance: tuple[tuple[float, ...], ...] | None  # 3 x 3
    expanded_95: tuple[float, float, float] | None  # per coordinate
    k95_3d: float | None
    radius95: float | None
    dof: float | None  # effective dof of the 3-D covariance; math.inf = a-priori
    rejected: bool = False
    extra: Mapping[str, Any] = field(default_factory=dict)

    @property
    def u(self) -> tuple[float, float, float] | None:
        """Standard uncertainties sqrt(C_ii), mm."""
        if self.covariance is None:
            return None
        return tuple(math.sqrt(max(self.covariance[i][i], 0.0)) for i in range(3))


@dataclass(frozen=True)
class PointSet:
    """The points of one job result (:func:`measured_points`)."""

    kind: str
    what: str
    points: list[MeasuredPoint]
    extra_columns: list[str]
    probability: float = PROBABILITY
    calibration_version: Mapping[str, Any] | None = None


def _f(x: Any) -> float | None:
    """A finite float, else None (JSON null, NaN)."""
    if x is None or isinstance(x, bool):
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(v: Any) -> tuple[float, float, float] | None:
    if v is None:
        return None
    out = tuple(_f(c) for c in v)
    return None if any(c is None for c in out) else out  # type: ignore[return-value]


def _mat(c: Any) -> tuple[tuple[float, ...], ...] | None:
    if c is None:
        return None
    rows = tuple(_vec(r) for r in c)
    return None if any(r is None for r in rows) else rows  # type: ignore[return-value]


def _at(seq: Any, i: int) -> Any:
    return seq[i] if seq is not None and i < len(seq) else None


def _dof(x: Any, ok: bool) -> float | None:
    """JSON dof (null = infinite or not applicable): inf for a solved point."""
    v = _f(x)
    return v if v is not None else (math.inf if ok else None)


def _radius(cov: tuple | None, k: float | None) -> float | None:
    if cov is None or k is None:
        return None
    return _f(region_radius(np.array(cov, float), k))


def measured_points(kind: str, result: Mapping[str, Any]) -> PointSet:
    """The points of a succeeded job's result payload (as ``GET /v1/jobs/{id}/result``
    gives it). Raises :class:`NoPoints` for kinds without points."""
    try:
        build = _BUILDERS[kind]
    except KeyError:
        raise NoPoints(f"a {kind} job has no measured points (points are exported for "
                       + ", ".join(f"{k} ({v})" for k, v in POINT_KINDS.items())
                       + ")") from None
    points, extra = build(result)
    return PointSet(kind=kind, what=POINT_KINDS[kind], points=points, extra_columns=extra,
                    probability=float((result.get("coverage") or {}).get("probability")
                                      or PROBABILITY),
                    calibration_version=result.get("calibration_version"))


def _ml_measure(r: Mapping[str, Any]) -> tuple[list[MeasuredPoint], list[str]]:
    """Trilaterated points: every figure is the result's own (expanded_95, radius_95,
    coverage_factor, coverage_dof)."""
    messages = r.get("messages") or {}
    ids = r.get("point_ids")
    out = []
    for i, xyz in enumerate(r.get("points") or []):
        code = _at(r.get("status"), i)
        ok = bool(_at(r.get("ok"), i))
        out.append(MeasuredPoint(
            row=i + 1, point_id=_at(ids, i),
            status=str(messages.get(str(code), f"status {code}")) if code is not None else "",
            xyz=_vec(xyz), covariance=_mat(_at(r.get("covariance"), i)),
            expanded_95=_vec(_at(r.get("expanded_95"), i)),
            k95_3d=_f(_at(r.get("coverage_factor"), i)),
            radius95=_f(_at(r.get("radius_95"), i)),
            dof=_dof(_at(r.get("coverage_dof"), i), ok),
            extra={"pdop": _f(_at(r.get("pdop"), i)),
                   "rms_residual_mm": _f(_at(r.get("rms_residual"), i)),
                   "n_readings": _at(r.get("n_used"), i)}))
    return out, ["pdop", "rms_residual_mm", "n_readings"]


def _wmps_measure(r: Mapping[str, Any]) -> tuple[list[MeasuredPoint], list[str]]:
    """Positioned receivers. The result carries the factors (coverage.k: 3-D,
    coverage.k_axis: one coordinate) with the covariances; U95 = k_axis u and the radius
    k sqrt(lambda_max(C)) are computed from them here, as the engines do for the other
    kinds."""
    cov_info = r.get("coverage") or {}
    ids = r.get("receiver_ids")
    out = []
    for i, xyz in enumerate(r.get("positions") or []):
        status = _at(r.get("status"), i) or ""
        ok = status == "ok"
        cov = _mat(_at(r.get("covariance"), i))
        k3, k1 = _f(_at(cov_info.get("k"), i)), _f(_at(cov_info.get("k_axis"), i))
        u = None if cov is None else [math.sqrt(max(cov[a][a], 0.0)) for a in range(3)]
        rejected = _at(r.get("rejected"), i)
        n_rej = int(np.sum(np.asarray(rejected, bool))) if rejected is not None else None
        out.append(MeasuredPoint(
            row=i + 1, point_id=_at(ids, i), status=str(status), xyz=_vec(xyz),
            covariance=cov,
            expanded_95=None if u is None or k1 is None else tuple(k1 * s for s in u),
            k95_3d=k3, radius95=_radius(cov, k3),
            dof=_dof(_at(cov_info.get("dof"), i), ok),
            rejected=False,
            extra={"geometry": _f(_at(r.get("geometry"), i)),
                   "n_planes": _at(r.get("n_planes"), i), "planes_rejected": n_rej,
                   "chi2": _f(_at(r.get("chi2"), i)), "dof": _at(r.get("dof"), i),
                   "outlier": _at(r.get("outlier"), i)}))
    return out, ["geometry", "n_planes", "planes_rejected", "chi2", "dof", "outlier"]


def _selfcal(r: Mapping[str, Any]) -> tuple[list[MeasuredPoint], list[str]]:
    """Self-calibration targets (nuisance parameters of the adjustment): the result's
    target_covariances, target_expanded_95, target_radius_95 and its coverage (one dof for
    all). A target dropped by data snooping is ``rejected`` (no coordinates); readings
    dropped from a kept target are named in ``rejected_readings``."""
    cov_info = r.get("coverage") or {}
    stations = list(r.get("station_ids") or [])
    dropped: set[int] = set()
    readings: dict[int, list[str]] = {}
    for e in r.get("rejected") or []:
        j = e.get("target")
        if not isinstance(j, int):
            continue
        if e.get("kind") == "target":
            dropped.add(j)
        elif isinstance(e.get("station"), int):
            s = e["station"]
            name = stations[s] if s < len(stations) else f"#{s + 1}"
            readings.setdefault(j, []).append(
                name + (" (absolute)" if e.get("kind") == "absolute" else ""))
    out = []
    for j, xyz in enumerate(r.get("targets") or []):
        p = _vec(xyz)
        out.append(MeasuredPoint(
            row=j + 1, point_id=None,
            status="rejected" if j in dropped else ("ok" if p is not None else "not solved"),
            xyz=p, covariance=_mat(_at(r.get("target_covariances"), j)),
            expanded_95=_vec(_at(r.get("target_expanded_95"), j)),
            k95_3d=_f(cov_info.get("k_3d")), radius95=_f(_at(r.get("target_radius_95"), j)),
            dof=_dof(cov_info.get("dof"), p is not None), rejected=j in dropped,
            extra={"pdop": _f(_at(r.get("pdop"), j)),
                   "rejected_readings": ";".join(readings.get(j, []))}))
    return out, ["pdop", "rejected_readings"]


def _orientation(r: Mapping[str, Any]) -> tuple[list[MeasuredPoint], list[str]]:
    """Receivers of a wMPS orientation bundle adjustment. The result carries their
    covariance (s0^2-scaled when ``calibration.meta.covariance_scaled_by_variance_factor``)
    and the adjustment's dof; the factors follow the coverage convention: t(0.975; dof)
    per coordinate, k_3d^2 = 3 F(0.95; 3, dof) (dof infinite for an unscaled one)."""
    meta = ((r.get("calibration") or {}).get("meta") or {})
    scaled = meta.get("covariance_scaled_by_variance_factor", True)
    f = coverage_dof(r.get("variance_factor"), r.get("dof")) if scaled else math.inf
    k1, k3 = coverage_factor(PROBABILITY, 1, f), coverage_factor(PROBABILITY, 3, f)
    ids = r.get("receiver_ids")
    out = []
    for i, xyz in enumerate(r.get("receiver_positions") or []):
        p, cov = _vec(xyz), _mat(_at(r.get("receiver_covariance"), i))
        u = None if cov is None else [math.sqrt(max(cov[a][a], 0.0)) for a in range(3)]
        out.append(MeasuredPoint(
            row=i + 1, point_id=_at(ids, i), status="ok" if p is not None else "not solved",
            xyz=p, covariance=cov,
            expanded_95=None if u is None else tuple(k1 * s for s in u),
            k95_3d=k3 if p is not None else None,
            radius95=_radius(cov, k3) if p is not None else None,
            dof=f if p is not None else None))
    return out, []


_BUILDERS = {"multilateration.measure": _ml_measure, "wmps.measure": _wmps_measure,
             "multilateration.selfcal": _selfcal, "wmps.orientation": _orientation}

POINT_COLUMNS = ["row", "point_id", "status", "x_mm", "y_mm", "z_mm",
                 "u_x_mm", "u_y_mm", "u_z_mm", "cov_xy_mm2", "cov_xz_mm2", "cov_yz_mm2",
                 "U95_x_mm", "U95_y_mm", "U95_z_mm", "k95_3d", "radius95_mm", "coverage_dof",
                 "rejected"]


def cell(x: Any) -> str:
    """One CSV cell: repr-exact floats, ``inf`` for an infinite dof, empty for None / NaN,
    ``true`` / ``false`` for booleans."""
    if x is None:
        return ""
    if isinstance(x, bool | np.bool_):
        return "true" if x else "false"
    if isinstance(x, int | np.integer):
        return str(int(x))
    if isinstance(x, float | np.floating):
        x = float(x)
        if math.isnan(x):
            return ""
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return repr(x)
    return str(x)


def _write(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> bytes:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")
    w.writerow(header)
    for row in rows:
        w.writerow([cell(v) for v in row])
    return buf.getvalue().encode("utf-8")


def point_row(p: MeasuredPoint, extra_columns: Sequence[str]) -> list[Any]:
    """The values of :data:`POINT_COLUMNS` (then the kind's extra columns) of a point."""
    c = p.covariance
    return [p.row, p.point_id, p.status, *(p.xyz or (None,) * 3), *(p.u or (None,) * 3),
            *((c[0][1], c[0][2], c[1][2]) if c is not None else (None,) * 3),
            *(p.expanded_95 or (None,) * 3), p.k95_3d, p.radius95, p.dof, p.rejected,
            *(p.extra.get(k) for k in extra_columns)]


def points_csv(points: PointSet) -> bytes:
    """The CSV of a job's points: :data:`POINT_COLUMNS` then the kind's own columns

    * ``multilateration.measure``: ``pdop``, ``rms_residual_mm``, ``n_readings``;
    * ``wmps.measure``: ``geometry`` (PDOP analogue), ``n_planes`` (used),
      ``planes_rejected``, ``chi2``, ``dof`` (of the point's fit), ``outlier`` (a plane
      test still above its critical value);
    * ``multilateration.selfcal``: ``pdop``, ``rejected_readings`` (stations whose reading
      of this target was removed by data snooping, ``;``-separated).

    ``status`` is ``ok`` for a solved point, else the reason (the result's own words);
    ``rejected`` is true for a target data snooping dropped.
    """
    return _write([*POINT_COLUMNS, *points.extra_columns],
                  [point_row(p, points.extra_columns) for p in points.points])


# --------------------------------------------------------------------------- stations
STATION_COLUMNS = ["station_id", "role", "x_mm", "y_mm", "z_mm", "u_x_mm", "u_y_mm", "u_z_mm",
                   "U95_x_mm", "U95_y_mm", "U95_z_mm", "k95_1d", "radius95_mm", "region_dims",
                   "k95_region", "dead_path_mm", "fixed_by_datum"]

_POSE = ("rot_x", "rot_y", "rot_z", "T_x", "T_y", "T_z")
_POSE_UNIT = ("rad",) * 3 + ("mm",) * 3
TRANSMITTER_COLUMNS = ["transmitter_id", "fixed",
                       "centre_x_mm", "centre_y_mm", "centre_z_mm",
                       "u_centre_x_mm", "u_centre_y_mm", "u_centre_z_mm",
                       "rotvec_x_rad", "rotvec_y_rad", "rotvec_z_rad",
                       "T_x_mm", "T_y_mm", "T_z_mm",
                       *(f"u_{p}_{u}" for p, u in zip(_POSE, _POSE_UNIT, strict=True)),
                       *(f"U95_{p}_{u}" for p, u in zip(_POSE, _POSE_UNIT, strict=True)),
                       "k95_1d"]


def stations_csv(kind_family: str, parameters: Mapping[str, Any], parameter_names: Sequence[str],
                 covariance: np.ndarray, variance_factor: float | None,
                 dof: int | None) -> bytes:
    """The CSV of a calibration version's stations (multilateration) or transmitters
    (wMPS), from the version's stored fields. Same bytes for the same version (nothing but
    the version's content goes in)."""
    cov = np.asarray(covariance, float)
    if kind_family == "wmps":
        return _transmitters(parameters, list(parameter_names), cov, variance_factor, dof)
    return _stations(parameters, list(parameter_names), cov, variance_factor, dof)


def _stations(p: Mapping[str, Any], names: list[str], cov: np.ndarray,
              vf: float | None, dof: int | None) -> bytes:
    """One row per station, then the home point (``P0``, role ``home``). Coordinates fixed
    by the datum (3-2-1: B1 all, B2 y and z, B3 z) have no uncertainty (empty cells) and
    are listed in ``fixed_by_datum``. ``U95`` = t(0.975; f) u (``k95_1d``) and the station's
    95 % region in its free coordinates (``radius95_mm``, ``region_dims``, ``k95_region``)
    with f the version's dof (infinite without an estimated variance factor)."""
    from metrology.multilateration.calibration import station_regions

    stations = np.asarray(p.get("stations") or [], float).reshape(-1, 3)
    n = stations.shape[0]
    ids = list(p.get("station_ids") or [f"B{i + 1}" for i in range(n)])
    dead = p.get("dead_paths") or []
    f = coverage_dof(vf, dof)
    k1 = coverage_factor(PROBABILITY, 1, f)
    index = {nm: j for j, nm in enumerate(names)}
    regions = {r["station"]: r for r in station_regions(names, cov, n, f, PROBABILITY)}
    rows = []
    for i in [*range(1, n + 1), 0]:
        xyz = stations[i - 1] if i else np.asarray(p.get("home"), float).reshape(3)
        u = [None] * 3
        fixed = ""
        for a, ax in enumerate(_AXES):
            j = index.get(f"{ax}{i}")
            if j is None:
                fixed += ax
            else:
                u[a] = math.sqrt(max(float(cov[j, j]), 0.0))
        reg = regions.get(i) or {}
        rows.append([ids[i - 1] if i else "P0", "station" if i else "home", *map(float, xyz),
                     *u, *(None if s is None else k1 * s for s in u), k1,
                     reg.get("radius"), reg.get("dims"), reg.get("k"),
                     _f(dead[i - 1]) if i and i - 1 < len(dead) else None, fixed])
    return _write(STATION_COLUMNS, rows)


def _transmitters(p: Mapping[str, Any], names: list[str], cov: np.ndarray,
                  vf: float | None, dof: int | None) -> bytes:
    """One row per transmitter: head centre c = -R^T T with its standard uncertainty (as the
    version report shows it), the pose (rotation vector of R, translation T) and the
    standard / expanded uncertainties of the version's six pose parameters, whose rows in
    the covariance follow ``parameter_names``: ``rot_*`` is the small left rotation about
    the stored R (R = Exp([delta]x) R_hat), not a change of the rotation-vector components.
    A transmitter fixed by the datum (``fixed``) has no uncertainties (empty cells)."""
    from metrology.wmps import rotation_to_vector

    ids = list(p.get("transmitter_ids") or [])
    fixed = set(p.get("fixed") or [])
    scaled = (p.get("meta") or {}).get("covariance_scaled_by_variance_factor", True)
    f = coverage_dof(vf, dof) if scaled else math.inf
    k1 = coverage_factor(PROBABILITY, 1, f)
    index = {nm: j for j, nm in enumerate(names)}
    rows = []
    for i, tr in enumerate(p.get("transmitters") or []):
        tid = ids[i] if i < len(ids) else f"T{i + 1}"
        R, T = np.asarray(tr["R"], float), np.asarray(tr["T"], float)
        cols = [index.get(f"{tid}.{q}") for q in _POSE]
        est = i not in fixed and None not in cols
        u = ([math.sqrt(max(float(cov[j, j]), 0.0)) for j in cols] if est
             else [None] * 6)
        uc = [None] * 3
        if est:
            cc = transmitter_centre_cov(R, T, cov[np.ix_(cols, cols)])  # as the report
            uc = [math.sqrt(max(float(cc[a, a]), 0.0)) for a in range(3)]
        rows.append([tid, i in fixed, *map(float, -R.T @ T), *uc,
                     *map(float, rotation_to_vector(R)), *map(float, T), *u,
                     *(None if s is None else k1 * s for s in u), k1])
    return _write(TRANSMITTER_COLUMNS, rows)

