"""Measured points as a QIF 3.0 (ANSI/DMSC QIF 3.0, ISO 23952:2020) results document.

What is written and how our fields map to QIF elements is in ``docs/qif.md``; in short: a
``QIFDocument`` (versionQIF 3.0.0) with ``FileUnits`` (mm, rad) and one ``Results`` /
``MeasurementResultsSet`` / ``MeasurementResults`` whose ``MeasuredFeatures`` are one
``PointFeatureMeasurement`` per point: ``FeatureName`` (the point's id, else ``row-N``),
``Location`` (x y z, with the standard uncertainties as ``x|y|zCombinedUncertainty``) and
``Attributes`` carrying what QIF has no element for (expanded uncertainties, the 95 %
radius, coverage factor and dof, the covariance, the status). No ``Features`` (nominals,
items) and no ``Characteristics``: the service measures points, it does not inspect a part
against tolerances, so the inspection status is ``NOT_CALCULATED``.

Written with :mod:`xml.etree.ElementTree` (no QIF library exists for Python; full bindings
can be generated from the XSD, see the doc). Deterministic: the same result gives the same
bytes (ids, QPIds derived from the job id, times from the stored rows).
"""

from __future__ import annotations

import math
import uuid
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from datetime import UTC, datetime
from decimal import Decimal
from typing import Any

from service.registry.tables import MeasuredPoint, PointSet

QIF_NS = "http://qifstandards.org/xsd/qif3"
XSI_NS = "http://www.w3.org/2001/XMLSchema-instance"
QIF_VERSION = "3.0.0"
SCHEMA_LOCATION = f"{QIF_NS} QIFApplications/QIFDocument.xsd"
#: prefix of the names of our QIF ``Attributes`` (QIF's user-defined name/value pairs)
ATTR = "lvmcal."
_QPID_NAMESPACE = uuid.UUID("5b0c2f0e-8f4a-5d1e-9c61-3f7f7d1a2b10")

ET.register_namespace("", QIF_NS)
ET.register_namespace("xsi", XSI_NS)


def qpid(*parts: str) -> str:
    """A deterministic QIF persistent id (UUID form) for ``parts``."""
    return str(uuid.uuid5(_QPID_NAMESPACE, "/".join(parts)))


def _q(tag: str) -> str:
    return f"{{{QIF_NS}}}{tag}"


def _sub(parent: ET.Element, tag: str, text: str | None = None, **attrs: str) -> ET.Element:
    el = ET.SubElement(parent, _q(tag), attrs)
    if text is not None:
        el.text = text
    return el


def double(x: float) -> str:
    """xs:double text that reads back as the same float (``repr``)."""
    return repr(float(x))


def decimal(x: float) -> str:
    """xs:decimal text (no exponent) that reads back as the same float."""
    return format(Decimal(repr(float(x))), "f")


def _time(t: datetime | str | None) -> str | None:
    if t is None:
        return None
    if isinstance(t, str):
        t = datetime.fromisoformat(t.replace("Z", "+00:00"))
    if t.tzinfo is None:
        t = t.replace(tzinfo=UTC)
    return t.astimezone(UTC).isoformat()


def _attributes(parent: ET.Element, items: list[tuple[str, str, str]]) -> None:
    """QIF ``Attributes`` (name, element, value); nothing when ``items`` is empty."""
    if not items:
        return
    attrs = _sub(parent, "Attributes", n=str(len(items)))
    for name, element, value in items:
        _sub(attrs, element, name=ATTR + name, value=value)


def _point_attributes(p: MeasuredPoint, probability: float) -> list[tuple[str, str, str]]:
    out: list[tuple[str, str, str]] = [("row", "AttributeI1", str(p.row)),
                                       ("status", "AttributeStr", p.status)]
    if p.rejected:
        out.append(("rejected", "AttributeBool", "true"))
    pct = f"{100 * probability:g}"
    if p.expanded_95 is not None:
        out.append((f"expanded_uncertainty_{pct}_xyz_mm", "AttributeD3",
                    " ".join(map(double, p.expanded_95))))
    if p.radius95 is not None:
        out.append((f"radius_{pct}_mm", "AttributeD1", double(p.radius95)))
    if p.k95_3d is not None:
        out.append((f"coverage_factor_{pct}_3d", "AttributeD1", double(p.k95_3d)))
    if p.dof is not None and p.xyz is not None:
        out.append(("coverage_dof", "AttributeStr" if math.isinf(p.dof) else "AttributeD1",
                    "inf" if math.isinf(p.dof) else double(p.dof)))
    c = p.covariance
    if c is not None and p.xyz is not None:
        out.append(("covariance_xx_yy_zz_mm2", "AttributeD3",
                    " ".join(double(c[i][i]) for i in range(3))))
        out.append(("covariance_xy_xz_yz_mm2", "AttributeD3",
                    " ".join(double(v) for v in (c[0][1], c[0][2], c[1][2]))))
    return out


def points_qif(points: PointSet, *, job: Mapping[str, Any],
               session: Mapping[str, Any] | None = None,
               network: Mapping[str, Any] | None = None,
               software_version: str = "") -> bytes:
    """The QIF 3.0 document of a job's points.

    ``job``: id, kind, finished_at, qa_verdict; ``session``: id, sha256, operator,
    measured_at; ``network``: id, name. Only stored values go in, so the bytes are stable.
    """
    job_id = str(job["id"])
    root = ET.Element(_q("QIFDocument"), {"versionQIF": QIF_VERSION, "idMax": "0",
                                          f"{{{XSI_NS}}}schemaLocation": SCHEMA_LOCATION})
    _sub(root, "QPId", qpid("job", job_id, "qif-document"))
    version = _sub(root, "Version")
    if (t := _time(job.get("finished_at"))) is not None:
        _sub(version, "TimeCreated", t)
    header = _sub(root, "Header")
    app = _sub(header, "Application")
    _sub(app, "Name", f"lvmcal {software_version}".strip())
    net = network or {}
    cal = points.calibration_version or {}
    desc = f"{points.what} of job {job_id} ({points.kind})"
    if net.get("id"):
        desc += f", network {net['id']}"
    if cal.get("number") is not None:
        desc += f", calibration version {cal['number']}"
    _sub(header, "Description", desc + "; coordinates in the calibration's datum frame, mm")
    units = _sub(_sub(root, "FileUnits"), "PrimaryUnits")
    ang = _sub(units, "AngularUnit")
    _sub(ang, "SIUnitName", "radian")
    _sub(ang, "UnitName", "rad")
    lin = _sub(units, "LinearUnit")
    _sub(lin, "SIUnitName", "meter")
    _sub(lin, "UnitName", "mm")
    _sub(_sub(lin, "UnitConversion"), "Factor", "0.001")

    next_id = iter(range(1, 10**9))
    results = _sub(_sub(_sub(root, "Results"), "MeasurementResultsSet", n="1"),
                   "MeasurementResults", id=str(next(next_id)))
    info: list[tuple[str, str, str]] = [("job_id", "AttributeStr", job_id),
                                        ("kind", "AttributeStr", points.kind),
                                        ("points", "AttributeStr", points.what)]
    if net.get("id"):
        info.append(("network_id", "AttributeStr", str(net["id"])))
    if cal.get("number") is not None:
        info.append(("calibration_version", "AttributeI1", str(int(cal["number"]))))
    if cal.get("id"):
        info.append(("calibration_version_id", "AttributeStr", str(cal["id"])))
    if job.get("qa_verdict"):
        info.append(("qa_verdict", "AttributeStr", str(job["qa_verdict"])))
    if session and session.get("sha256"):
        info.append(("session_sha256", "AttributeStr", str(session["sha256"])))
    info.append(("coverage_probability", "AttributeD1", double(points.probability)))
    _attributes(results, info)
    trace = _sub(results, "InspectionTraceability")
    _sub(trace, "ReportNumber", job_id)
    if session and (t := _time(session.get("measured_at"))) is not None:
        _sub(trace, "InspectionStart", t)
    if session and session.get("operator"):
        _sub(_sub(trace, "InspectionOperator"), "Name", str(session["operator"]))
    _sub(results, "ThisResultsInstanceQPId", qpid("job", job_id, "results"))
    if points.points:
        feats = _sub(results, "MeasuredFeatures", n=str(len(points.points)))
        for p in points.points:
            m = _sub(feats, "PointFeatureMeasurement", id=str(next(next_id)))
            _attributes(m, _point_attributes(p, points.probability))
            _sub(m, "FeatureName", p.point_id or f"row-{p.row}")
            if p.xyz is not None:
                u = p.u
                loc = {} if u is None else {f"{ax}CombinedUncertainty": decimal(s)
                                            for ax, s in zip("xyz", u, strict=True)}
                _sub(m, "Location", " ".join(map(double, p.xyz)), **loc)
    _sub(_sub(results, "InspectionStatus"), "InspectionStatusEnum", "NOT_CALCULATED")
    root.set("idMax", str(next(next_id) - 1))
    ET.indent(root, space=" ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"
