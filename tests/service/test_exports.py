"""Results out: points.csv / points.qif of jobs and stations.csv of versions carry the JSON
result's and the version's own figures, exactly, with stable bytes (ETag, 304)."""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from service.registry import qif, tables
from service.usecases.jobs import execute_job
from tests.support.sessions import relative_lengths, selfcal_truth, selfcal_upload
from tests.support.wmps_sessions import measure_upload, orientation_upload

REVIEWER = {"X-Actor": "rita.reviewer", "X-Roles": "reviewer"}
NS = {"q": qif.QIF_NS}


def run_upload(client, body: dict) -> dict:
    """Upload and run the job here (no documents rendered: not needed for exports)."""
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 202, r.text
    execute_job(r.json()["job"]["id"], "test-worker")
    return client.get(f"/v1/jobs/{r.json()['job']['id']}").json()


def _activate(client, network: str, number: int = 1) -> None:
    base = f"/v1/networks/{network}/versions/{number}"
    assert client.post(base + "/approve", headers=REVIEWER, json={
        "meaning": "reviewed residuals and uncertainties; approved for use"}).status_code == 200
    assert client.post(base + "/activate", headers=REVIEWER, json={}).status_code == 200


@pytest.fixture
def ml(client, network) -> dict:
    """A self-calibration (version 1, active) and a measurement with it: 5 points seen by
    all four stations, one by two only (not solved)."""
    rng = np.random.default_rng(21)
    st, home, tg = selfcal_truth(rng, m=15)
    selfcal = run_upload(client, selfcal_upload(
        network, relative_lengths(st, home, tg, 0.001, rng), 0.001,
        nominal=st + rng.uniform(-100, 100, st.shape)))
    assert selfcal["status"] == "succeeded", selfcal
    _activate(client, network)
    pts = tg[:6] + 50.0
    d = np.linalg.norm(pts[:, None] - st[None], axis=2) - np.linalg.norm(home - st, axis=1)
    lengths = (d + rng.normal(0, 0.001, d.shape)).tolist()
    lengths[4][2] = lengths[4][3] = None  # two readings: "too few readings"
    measure = run_upload(client, {
        "network_id": network, "kind": "multilateration.measure",
        "measured_at": "2026-12-02T09:00:00Z", "operator": "J. Smith",
        "data": {"station_ids": ["B1", "B2", "B3", "B4"], "sigma": 0.001, "lengths": lengths,
                 "point_ids": [f"W{i}" for i in range(6)]}})
    assert measure["status"] == "succeeded", measure
    return {"selfcal": selfcal, "measure": measure, "network": network}


def _result(client, job: dict) -> dict:
    return client.get(f"/v1/jobs/{job['id']}/result").json()["result"]


def _rows(r) -> tuple[list[str], list[dict[str, str]]]:
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "text/csv; charset=utf-8"
    assert r.headers["content-disposition"].startswith("attachment; filename=")
    text = r.content.decode("utf-8")
    assert not text.startswith("\ufeff") and not text.startswith("#")
    reader = csv.DictReader(io.StringIO(text, newline=""))
    return list(reader.fieldnames or []), list(reader)


def _num(cell: str) -> float | None:
    return None if cell == "" else float(cell)


def _conditional(client, url: str, r) -> None:
    """ETag = SHA-256 of the bytes, the same bytes again, 304 on If-None-Match."""
    assert r.headers["etag"] == f'"{hashlib.sha256(r.content).hexdigest()}"'
    again = client.get(url)
    assert again.content == r.content and again.headers["etag"] == r.headers["etag"]
    nm = client.get(url, headers={"If-None-Match": r.headers["etag"]})
    assert nm.status_code == 304 and nm.content == b""
    assert client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200


def test_measurement_points_csv_equals_the_json_result(client, ml):
    res = _result(client, ml["measure"])
    url = f"/v1/jobs/{ml['measure']['id']}/points.csv"
    r = client.get(url)
    header, rows = _rows(r)
    assert header == [*tables.POINT_COLUMNS, "pdop", "rms_residual_mm", "n_readings"]
    assert [row["point_id"] for row in rows] == res["point_ids"]
    assert [int(row["row"]) for row in rows] == list(range(1, 7))
    for i, row in enumerate(rows):
        if not res["ok"][i]:
            assert row["status"] == res["messages"][str(res["status"][i])]
            assert row["status"].startswith("too few readings")
            assert all(row[c] == "" for c in ("x_mm", "u_x_mm", "U95_z_mm", "radius95_mm"))
            continue
        cov = res["covariance"][i]
        assert row["status"] == "ok" and row["rejected"] == "false"
        assert [float(row[f"{a}_mm"]) for a in "xyz"] == res["points"][i]
        # standard uncertainties: sqrt of the covariance diagonal, as the result states
        u = [float(row[f"u_{a}_mm"]) for a in "xyz"]
        assert u == [math.sqrt(cov[k][k]) for k in range(3)] == res["sigmas"][i]
        assert [float(row[c]) for c in ("cov_xy_mm2", "cov_xz_mm2", "cov_yz_mm2")] == [
            cov[0][1], cov[0][2], cov[1][2]]
        assert [float(row[f"U95_{a}_mm"]) for a in "xyz"] == res["expanded_95"][i]
        assert float(row["radius95_mm"]) == res["radius_95"][i]
        assert float(row["k95_3d"]) == res["coverage_factor"][i]
        assert float(row["coverage_dof"]) == res["coverage_dof"][i]
        assert float(row["pdop"]) == res["pdop"][i]
        assert int(row["n_readings"]) == res["n_used"][i] == 4
    assert sum(row["status"] == "ok" for row in rows) == res["n_ok"] == 5
    _conditional(client, url, r)


def test_selfcal_targets_and_version_stations_csv(client, ml):
    res = _result(client, ml["selfcal"])
    header, rows = _rows(client.get(f"/v1/jobs/{ml['selfcal']['id']}/points.csv"))
    assert header[-2:] == ["pdop", "rejected_readings"] and len(rows) == 15
    for j, row in enumerate(rows):
        assert [float(row[f"{a}_mm"]) for a in "xyz"] == res["targets"][j]
        assert [float(row[f"u_{a}_mm"]) for a in "xyz"] == res["target_sigmas"][j]
        assert [float(row[f"U95_{a}_mm"]) for a in "xyz"] == res["target_expanded_95"][j]
        assert float(row["radius95_mm"]) == res["target_radius_95"][j]
        assert float(row["k95_3d"]) == res["coverage"]["k_3d"]
        assert float(row["coverage_dof"]) == res["coverage"]["dof"]

    network = ml["network"]
    url = f"/v1/networks/{network}/versions/1/stations.csv"
    r = client.get(url)
    header, rows = _rows(r)
    assert header == tables.STATION_COLUMNS
    assert [row["station_id"] for row in rows] == ["B1", "B2", "B3", "B4", "P0"]
    assert [row["fixed_by_datum"] for row in rows] == ["xyz", "yz", "z", "", ""]
    cov = np.array(client.get(f"/v1/networks/{network}/versions/1/covariance").json()["matrix"])
    names = res["parameter_names"]
    expanded = dict(zip(names, res["parameter_expanded_95"], strict=True))
    regions = {g["station"]: g for g in res["station_regions_95"]}
    for i, row in enumerate(rows):
        st = i + 1 if i < 4 else 0
        xyz = res["stations"][i] if st else res["home"]
        assert [float(row[f"{a}_mm"]) for a in "xyz"] == xyz
        for a in "xyz":
            name = f"{a}{st}"
            if name in names:  # estimated: sqrt of the version's covariance diagonal
                k = names.index(name)
                assert float(row[f"u_{a}_mm"]) == math.sqrt(cov[k, k])
                assert float(row[f"U95_{a}_mm"]) == pytest.approx(expanded[name], rel=1e-15)
            else:  # fixed by the datum
                assert row[f"u_{a}_mm"] == row[f"U95_{a}_mm"] == "" and a in row["fixed_by_datum"]
        reg = regions[st]
        assert _num(row["radius95_mm"]) == pytest.approx(reg["radius"], rel=1e-12) \
            if reg["radius"] is not None else row["radius95_mm"] == ""
        if st:
            assert float(row["dead_path_mm"]) == res["dead_paths"][i]
    assert float(rows[0]["k95_1d"]) == pytest.approx(res["coverage"]["k_1d"], rel=1e-15)
    _conditional(client, url, r)
    # the version's state is not in the table: a transition leaves its bytes alone
    assert client.post(f"/v1/networks/{network}/versions/1/retire", headers=REVIEWER,
                       json={"reason": "replaced"}).status_code == 200
    assert client.get(url).content == r.content


def test_points_qif_carries_the_points_and_their_uncertainties(client, ml):
    res = _result(client, ml["measure"])
    url = f"/v1/jobs/{ml['measure']['id']}/points.qif"
    r = client.get(url)
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/xml")
    assert r.headers["content-disposition"].endswith('points.qif"')
    _conditional(client, url, r)
    root = ET.fromstring(r.content)
    assert root.tag == f"{{{qif.QIF_NS}}}QIFDocument" and root.get("versionQIF") == "3.0.0"
    ids = [int(e.get("id")) for e in root.iter() if e.get("id") is not None]
    assert len(ids) == len(set(ids)) and int(root.get("idMax")) == max(ids)
    assert root.find("q:FileUnits/q:PrimaryUnits/q:LinearUnit/q:UnitName", NS).text == "mm"
    results = root.find("q:Results/q:MeasurementResultsSet/q:MeasurementResults", NS)
    info = {a.get("name"): a.get("value") for a in results.find("q:Attributes", NS)}
    assert info["lvmcal.job_id"] == ml["measure"]["id"]
    assert info["lvmcal.calibration_version"] == "1"
    trace = results.find("q:InspectionTraceability", NS)
    assert trace.find("q:InspectionOperator/q:Name", NS).text == "J. Smith"
    assert results.find("q:InspectionStatus/q:InspectionStatusEnum", NS).text == "NOT_CALCULATED"
    feats = results.findall("q:MeasuredFeatures/q:PointFeatureMeasurement", NS)
    assert [f.find("q:FeatureName", NS).text for f in feats] == res["point_ids"]
    for i, f in enumerate(feats):
        attrs = {a.get("name"): a.get("value") for a in f.find("q:Attributes", NS)}
        loc = f.find("q:Location", NS)
        if not res["ok"][i]:
            assert loc is None and attrs["lvmcal.status"].startswith("too few readings")
            continue
        assert [float(v) for v in loc.text.split()] == res["points"][i]
        cov = res["covariance"][i]
        assert [float(loc.get(f"{a}CombinedUncertainty")) for a in "xyz"] == [
            math.sqrt(cov[k][k]) for k in range(3)]
        assert "e" not in loc.get("zCombinedUncertainty").lower()  # xs:decimal
        assert [float(v) for v in attrs["lvmcal.expanded_uncertainty_95_xyz_mm"].split()
                ] == res["expanded_95"][i]
        assert float(attrs["lvmcal.radius_95_mm"]) == res["radius_95"][i]
        assert [float(v) for v in attrs["lvmcal.covariance_xy_xz_yz_mm2"].split()] == [
            cov[0][1], cov[0][2], cov[1][2]]


def test_wmps_positions_and_transmitters(client):
    from scipy.spatial.transform import Rotation

    from metrology.wmps.model import Transmitter

    assert client.post("/v1/networks", json={"id": "wm", "name": "iGPS hall",
                                             "kind": "wmps"}).status_code == 201
    sc, body = orientation_upload("wm", seed=4)
    job = run_upload(client, body)
    assert job["status"] == "succeeded", job
    _activate(client, "wm")
    _pts, body = measure_upload("wm", sc.transmitters_true, np.random.default_rng(9),
                                n_points=8)
    job = run_upload(client, body)
    assert job["status"] == "succeeded", job
    res = _result(client, job)
    header, rows = _rows(client.get(f"/v1/jobs/{job['id']}/points.csv"))
    assert header[-6:] == ["geometry", "n_planes", "planes_rejected", "chi2", "dof", "outlier"]
    assert [row["point_id"] for row in rows] == res["receiver_ids"]
    k, k_axis = res["coverage"]["k"], res["coverage"]["k_axis"]
    for i, row in enumerate(rows):
        assert row["status"] == res["status"][i] == "ok"
        cov = np.array(res["covariance"][i])
        u = np.sqrt(np.diag(cov))
        assert [float(row[f"{a}_mm"]) for a in "xyz"] == res["positions"][i]
        assert [float(row[f"u_{a}_mm"]) for a in "xyz"] == u.tolist()
        np.testing.assert_allclose([float(row[f"U95_{a}_mm"]) for a in "xyz"], k_axis[i] * u,
                                   rtol=1e-15)
        assert float(row["radius95_mm"]) == pytest.approx(
            k[i] * math.sqrt(np.linalg.eigvalsh(cov)[-1]), rel=1e-12)
        assert float(row["geometry"]) == res["geometry"][i]
        assert int(row["n_planes"]) == res["n_planes"][i]

    v = client.get("/v1/networks/wm/versions/1").json()
    cov = np.array(client.get("/v1/networks/wm/versions/1/covariance").json()["matrix"])
    header, rows = _rows(client.get("/v1/networks/wm/versions/1/stations.csv"))
    assert header == tables.TRANSMITTER_COLUMNS
    p, names = v["parameters"], v["parameter_names"]
    assert [row["transmitter_id"] for row in rows] == p["transmitter_ids"]
    for i, row in enumerate(rows):
        tid, tr = p["transmitter_ids"][i], p["transmitters"][i]
        R, T = np.array(tr["R"]), np.array(tr["T"])
        assert row["fixed"] == "false"
        np.testing.assert_allclose([float(row[f"rotvec_{a}_rad"]) for a in "xyz"],
                                   Rotation.from_matrix(R).as_rotvec(), rtol=1e-9, atol=1e-12)
        assert [float(row[f"T_{a}_mm"]) for a in "xyz"] == tr["T"]
        np.testing.assert_allclose([float(row[f"centre_{a}_mm"]) for a in "xyz"], -R.T @ T,
                                   rtol=1e-14)
        cols = [names.index(f"{tid}.{q}") for q in ("rot_x", "rot_y", "rot_z",
                                                     "T_x", "T_y", "T_z")]
        assert [float(row[f"u_{q}"]) for q in ("rot_x_rad", "rot_y_rad", "rot_z_rad",
                                               "T_x_mm", "T_y_mm", "T_z_mm")] == [
            math.sqrt(cov[j, j]) for j in cols]
        # the centre's uncertainty: a numerical Jacobian of c = -R^T T over the version's
        # own pose update (Transmitter.perturbed), not the analytic one of the module
        base = Transmitter(np.array(tr["planes"]), R, T)
        J = np.zeros((3, 6))
        for q in range(6):
            d = np.zeros(6)
            d[q] = 1e-7 if q < 3 else 1e-4
            J[:, q] = (base.perturbed(d).centre - base.perturbed(-d).centre) / (2 * d[q])
        want = np.sqrt(np.diag(J @ cov[np.ix_(cols, cols)] @ J.T))
        np.testing.assert_allclose([float(row[f"u_centre_{a}_mm"]) for a in "xyz"], want,
                                   rtol=1e-5)


def test_jobs_without_points_or_result_are_problems(client, network):
    from service.api.examples import PLAN as PLAN_EXAMPLE

    plan = run_upload(client, {**PLAN_EXAMPLE, "network_id": network})
    assert plan["status"] == "succeeded", plan
    for ext in ("csv", "qif"):
        r = client.get(f"/v1/jobs/{plan['id']}/points.{ext}")
        assert r.status_code == 404 and r.json()["type"].endswith("/no_points")
        assert "multilateration.plan" in r.json()["detail"]
    rng = np.random.default_rng(2)
    st, home, tg = selfcal_truth(rng, m=12)
    queued = client.post("/v1/sessions", json=selfcal_upload(
        network, relative_lengths(st, home, tg, 0.001, rng), 0.001, nominal=st)).json()
    r = client.get(f"/v1/jobs/{queued['job']['id']}/points.csv")
    assert r.status_code == 409 and r.json()["type"].endswith("/not_finished")
    assert client.get("/v1/jobs/nope/points.csv").status_code == 404
    assert client.get(f"/v1/networks/{network}/versions/7/stations.csv").status_code == 404


def test_tables_pure_functions_edge_cases():
    """A rejected target and a target-free kind, without the service."""
    res = {"targets": [[1.0, 2.0, 3.0], [None, None, None]], "station_ids": ["A", "B"],
           "target_covariances": [np.eye(3).tolist(), [[None] * 3] * 3],
           "target_expanded_95": [[2.0, 2.0, 2.0], [None] * 3], "target_radius_95": [3.0, None],
           "coverage": {"probability": 0.95, "dof": None, "k_1d": 1.96, "k_3d": 2.8},
           "pdop": [1.5, None],
           "rejected": [{"target": 1, "kind": "target"},
                        {"target": 0, "station": 1, "kind": "relative"}]}
    ps = tables.measured_points("multilateration.selfcal", res)
    a, b = ps.points
    assert (a.status, a.rejected, a.dof, a.extra["rejected_readings"]) == ("ok", False,
                                                                            math.inf, "B")
    assert (b.status, b.rejected, b.xyz, b.dof) == ("rejected", True, None, None)
    text = tables.points_csv(ps).decode()
    assert text.splitlines()[1].split(",")[17:19] == ["inf", "false"]
    assert text.splitlines()[2].split(",")[2] == "rejected"
    assert tables.cell(0.1) == "0.1" and tables.cell(1e-300) == "1e-300"
    assert float(qif.decimal(1e-7)) == 1e-7 and "e" not in qif.decimal(1e-7)
    with pytest.raises(tables.NoPoints):
        tables.measured_points("wmps.import", {})
    doc = qif.points_qif(ps, job={"id": "j1", "kind": "multilateration.selfcal"})
    feats = ET.fromstring(doc).findall(".//q:PointFeatureMeasurement", NS)
    assert [f.find("q:FeatureName", NS).text for f in feats] == ["row-1", "row-2"]
    assert feats[1].find("q:Location", NS) is None


@pytest.mark.skipif(not os.environ.get("LVMCAL_QIF_XSD"),
                    reason="set LVMCAL_QIF_XSD to QIFApplications/QIFDocument.xsd (docs/qif.md)")
def test_points_qif_is_valid_against_the_qif_schema(client, ml):
    etree = pytest.importorskip("lxml.etree")
    schema = etree.XMLSchema(etree.parse(os.environ["LVMCAL_QIF_XSD"]))
    for job in (ml["measure"], ml["selfcal"]):
        doc = etree.fromstring(client.get(f"/v1/jobs/{job['id']}/points.qif").content)
        assert schema.validate(doc), schema.error_log
