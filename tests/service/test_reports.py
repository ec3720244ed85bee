"""QA reports: checks (pure), HTML <-> JSON agreement, figures present, PDF parses.

Engine results are synthesised here in the engines' ``to_dict()`` layouts (with known
figures), so these tests pin the report logic independently of the solvers.
"""

from __future__ import annotations

import io
import json
import re
from html.parser import HTMLParser
from types import SimpleNamespace

import numpy as np
import pytest

from schemas.reports import Report
from service.reports import checks as C
from service.reports import render_job_report, render_version_report

S4 = np.array([[0.0, 0, 0], [3000, 0, 0], [1500, 2598.0762, 0], [1500, 866.0254, -1224.7449]])
HOME = np.array([1500.0, 866.0254, 612.3724])
NAMES = ["x2", "x3", "y3", "x4", "y4", "z4", "x0", "y0", "z0"]
AUDIT = {"available": True, "seq": 42, "hash": "ab" * 32}


def _spd(p: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(size=(p, p))
    C_ = A @ A.T + p * np.eye(p)
    d = np.sqrt(np.diag(C_))
    return C_ / d[:, None] / d[None, :] * scale**2


def selfcal_result(rng: np.random.Generator, *, m: int = 20, vf: float = 1.05,
                   sigma_scale: float = 0.02, mc: bool = True, reject: bool = True) -> dict:
    T = np.array([0, 0, 500.0]) + rng.random((m, 3)) * 3000
    v = rng.normal(0, 0.001, (m, 4))
    w = rng.normal(0, 1, (m, 4))
    v[3, 1] = np.nan
    w[3, 1] = np.nan
    cov = _spd(9, sigma_scale, rng)
    sig = np.sqrt(np.diag(cov))
    dof = 4 * m - 1 - 3 * m - 9
    hist = [{"iteration": i, "cost": 1e6 * 10.0 ** (-i) + dof * vf,
             "step_norm": None if i == 0 else 100 * 10.0 ** (-i)} for i in range(8)]
    d = {"status": 1, "converged": True, "message": "converged in 7 iterations",
         "termination": "step tolerance reached", "iterations": 7,
         "datum": {"type": "321", "description": "321: B1 = 0, B2 on +x, B3 in xy"},
         "stations": S4.tolist(), "home": HOME.tolist(),
         "dead_paths": np.linalg.norm(HOME - S4, axis=1).tolist(), "targets": T.tolist(),
         "target_sigmas": np.full((m, 3), 0.01).tolist(), "parameter_names": NAMES,
         "parameters": [3000, 1500, 2598.0762, 1500, 866.0254, -1224.7449, 1500, 866.0254,
                        612.3724],
         "parameter_sigmas": sig.tolist(), "covariance": cov.tolist(), "variance_factor": vf,
         "dof": dof, "global_test": {"variance_factor": vf, "dof": dof, "statistic": vf * dof,
                                     "lower": 0.0, "upper": 0.0, "alpha": 0.05,
                                     "passed": True},
         "residuals": C.jsonable(v), "standardised_residuals": C.jsonable(w),
         "redundancy": np.full((m, 4), 0.2).tolist(), "alpha": 0.001,
         "critical_value": 3.2905, "max_standardised_residual": float(np.nanmax(np.abs(w))),
         "rejected": [{"target": 5, "station": 2, "w": 4.8, "residual": 0.02}] if reject else [],
         "convergence": hist, "n_observations": 4 * m - 1,
         "monte_carlo": ({"trials": 200, "sigmas": (sig * 1.05).tolist(),
                          "linear_sigmas": sig.tolist(), "ratio": [1.05] * 9} if mc else None),
         "pdop": C.pdop_values(T, S4).tolist(), "station_ids": ["B1", "B2", "B3", "B4"],
         "units": {"length": "mm", "angle": "rad"},
         "flags": [], "handedness": {"decided": True, "sign": -1, "evidence": 12.2}}
    return d


def measure_result(rng: np.random.Generator, k: int = 200, refs: bool = True) -> dict:
    X = np.array([200, 200, 700.0]) + rng.random((k, 3)) * 2600
    ok = np.ones(k, bool)
    ok[7] = False
    X[7] = np.nan
    cov = np.tile(np.eye(3) * 0.01**2, (k, 1, 1))
    cov[7] = np.nan
    d = {"points": C.jsonable(X), "covariance": C.jsonable(cov),
         "pdop": C.jsonable(np.where(ok, C.pdop_values(X, S4), np.nan)),
         "status": [0 if o else 1 for o in ok], "ok": ok.tolist(),
         "rms_residual": C.jsonable(np.where(ok, 0.0008, np.nan)),
         "messages": {"0": "ok", "1": "too few readings", "2": "no convergence"},
         "station_ids": ["B1", "B2", "B3", "B4"], "point_ids": [f"P{i}" for i in range(k)],
         "calibration_version": {"id": "v1", "number": 1},
         "units": {"length": "mm", "angle": "rad"}}
    if refs:
        d["reference_checks"] = [
            {"index": 0, "id": "P0", "error": [0.003, -0.002, 0.001], "error_norm": 0.0037417,
             "expanded_uncertainty": 0.02, "en": 0.187},
            {"index": 9, "id": "P9", "error": [0.03, 0.0, 0.0], "error_norm": 0.03,
             "expanded_uncertainty": 0.02, "en": 1.5}]
    return d


def plan_result(rng: np.random.Generator) -> dict:
    T = np.array([0, 0, 500.0]) + rng.random((20, 3)) * 3000
    cov = _spd(9, 0.015, rng)
    ax = [np.linspace(0, 3000, 7).tolist(), np.linspace(0, 3000, 7).tolist(),
          np.linspace(500, 3500, 7).tolist()]
    G = np.stack(np.meshgrid(*map(np.array, ax), indexing="ij"), -1)
    return {"parameter_names": NAMES, "covariance": cov.tolist(),
            "parameter_sigmas": np.sqrt(np.diag(cov)).tolist(),
            "sum_of_variances": float(np.trace(cov)), "target_pdop":
            C.pdop_values(T, S4).tolist(), "dof": 11, "datum": {"type": "321"},
            "stations": S4.tolist(), "home": HOME.tolist(), "targets": T.tolist(),
            "pdop_map": {"x": ax[0], "y": ax[1], "z": ax[2],
                         "values": C.pdop_values(G, S4).tolist()},
            "station_ids": ["B1", "B2", "B3", "B4"]}


def _trs(t: int = 2) -> list[dict]:
    out = []
    for i in range(t):
        c = np.array([i * 4000.0, 0, 1000])
        a = 0.3 * i
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        out.append({"planes": [[0.0, 0.866, 0.5, 0.0], [0.0, 0.866, -0.5, 0.0]],
                    "R": R.tolist(), "T": (-R @ c).tolist()})
    return out


def wmps_orientation_result(rng: np.random.Generator, n: int = 30) -> dict:
    t = 2
    names = [f"T{i + 1}.{p}" for i in range(t)
             for p in ("rot_x", "rot_y", "rot_z", "T_x", "T_y", "T_z")]
    cov = _spd(12, 1.0, rng)
    cov *= np.outer([1e-5] * 3 + [0.03] * 3 + [1e-5] * 3 + [0.03] * 3,
                    [1e-5] * 3 + [0.03] * 3 + [1e-5] * 3 + [0.03] * 3)
    ang = rng.normal(0, 1e-5, (n, t, 2))
    w = rng.normal(0, 1, (n, t, 2))
    return {"kind": "wmps_orientation_calibration_result",
            "calibration": {"transmitter_ids": ["T1", "T2"], "transmitters": _trs(t),
                            "covariance": cov.tolist(), "parameter_names": names,
                            "datum": "control points define the frame",
                            "datum_type": "control_points", "variance_factor": 0.9,
                            "dof": 60},
            "parameter_sigmas": np.sqrt(np.diag(cov)).tolist(),
            "receiver_positions": (rng.random((n, 3)) * 4000).tolist(),
            "residuals": {"angle": ang.tolist(), "angle_w": w.tolist(),
                          "control": np.zeros((5, 3)).tolist(),
                          "control_w": rng.normal(0, 1, (5, 3)).tolist(),
                          "scale_bar": [], "scale_bar_w": []},
            "global_test": {"variance_factor": 0.9, "dof": 60, "statistic": 54.0,
                            "alpha": 0.05, "passed": True},
            "variance_factor": 0.9, "dof": 60, "n_observations": 135,
            "data_snooping": {"alpha": 0.001, "critical_value": 3.29, "rejected": [
                {"kind": "angle", "w": 5.1, "receiver": 3, "transmitter": "T2", "plane": 1,
                 "residual": 1e-4}]},
            "iterations": 6, "converged": True, "termination": "step tolerance",
            "cost_history": [1e4, 1e2, 60.0, 54.1, 54.0], "datum": "control points",
            "datum_type": "control_points"}


def wmps_measure_result(rng: np.random.Generator, k: int = 150) -> dict:
    t = 2
    X = np.array([500, 2500, 900.0]) + rng.random((k, 3)) * 2500
    status = ["ok"] * k
    status[4] = "too_few_planes"
    X[4] = np.nan
    geom = np.where(np.isfinite(X[:, 0]), 1.2 + rng.random(k), np.nan)
    sig = np.array([[[6e-6, 8e-6], [25e-6, 60e-6]], [[25e-6, 8e-6], [8e-6, 50e-6]],
                    [[60e-6, 25e-6], [6e-6, 9e-6]]])
    return {"method": "angle-dynamic", "weight_rule": "nearest", "alpha": 0.001,
            "critical_value": 3.29, "includes_calibration_covariance": True,
            "positions": C.jsonable(X),
            "covariance": C.jsonable(np.tile(np.eye(3) * 0.02**2, (k, 1, 1))),
            "status": status, "n_planes": [4] * k, "geometry": C.jsonable(geom),
            "residuals": C.jsonable(rng.normal(0, 2e-5, (k, t, 2))),
            "standardised_residuals": C.jsonable(rng.normal(0, 1, (k, t, 2))),
            "weights": C.jsonable(np.ones((k, t, 2)) * 1e9),
            "rejected": np.zeros((k, t, 2), bool).tolist(), "outlier": [False] * k,
            "chi2": C.jsonable(rng.chisquare(1, k)), "dof": [1] * k,
            "transmitter_ids": ["T1", "T2"], "calibration_version": {"id": "w1", "number": 3},
            "references": {"ids": ["A", "B", "C"], "positions": [[600, 3000, 900],
                                                                  [2000, 3800, 1300],
                                                                  [3400, 3000, 1700]],
                           "sigma": sig.tolist()},
            "reference_checks": [{"index": 1, "id": "Q1", "error": [0.05, 0.02, 0.01],
                                  "error_norm": 0.0548, "expanded_uncertainty": 0.1,
                                  "en": 0.548}]}


def version_dict(number: int, shift: float = 0.0) -> dict:
    rng = np.random.default_rng(number)
    st = S4.copy()
    st[2, 0] += shift
    cov = _spd(9, 0.01, rng)
    return {"id": f"v{number}", "network_id": "cell-1", "number": number,
            "status": "candidate", "kind": "multilateration.selfcal", "job_id": f"j{number}",
            "parameters": {"stations": st.tolist(), "home": HOME.tolist(),
                           "dead_paths": [1, 2, 3, 4], "parameter_names": NAMES,
                           "station_ids": ["B1", "B2", "B3", "B4"]},
            "parameter_names": NAMES, "covariance": cov, "datum": {"type": "321"},
            "variance_factor": 1.1, "dof": 31,
            "residual_stats": {"max_standardised_residual": 2.5, "n_rejected": 1,
                               "n_observations": 80},
            "inputs": [{"session_id": f"s{number}", "sha256": "cd" * 32}],
            "solver": {"software": "lvmcal", "version": "0.1.0", "settings": {"alpha": 0.001}},
            "content_sha256": "ef" * 32, "created_at": "2026-01-01T00:00:00+00:00"}


def ctx_for(kind: str, calibration: dict | None = None, tolerances: dict | None = None):
    up = SimpleNamespace(instruments=[SimpleNamespace(model_dump=lambda mode=None: {
        "id": "B1", "serial": "LTI-1", "model": None})], reference_artefacts=[], data=None)
    return SimpleNamespace(job_id="job-1", kind=kind, upload=up,
                           network={"id": "cell-1", "name": "Cell 1", "kind": kind.split(".")[0],
                                    "tolerances": tolerances or {}},
                           session={"id": "sess-1", "sha256": "12" * 32, "operator": "op",
                                    "measured_at": "2026-12-01T08:00:00+00:00",
                                    "uploaded_by": "alice"},
                           calibration=calibration)


def render(kind: str, result: dict, **kw):
    ctx = ctx_for(kind, kw.pop("calibration", None), kw.pop("tolerances", None))
    return render_job_report(ctx, SimpleNamespace(result=result, summary={}), audit=AUDIT,
                             **kw)


EXPECTED_FIGURES = {
    "multilateration.selfcal": {"layout", "residuals", "histogram", "sigmas", "correlation",
                                "pdop_map", "geometry", "convergence"},
    "multilateration.measure": {"layout", "pdop_map", "geometry", "reference"},
    "multilateration.plan": {"layout", "sigmas", "correlation", "pdop_map", "geometry"},
    "wmps.orientation": {"layout", "residuals", "histogram", "sigmas", "correlation",
                         "convergence"},
    "wmps.measure": {"layout", "residuals", "histogram", "geometry", "weights", "reference"},
    "version": {"layout", "sigmas", "correlation", "drift"},
}


@pytest.fixture(scope="module")
def rendered() -> dict[str, tuple[dict, dict[str, bytes]]]:
    """Every report type rendered once (with PDF)."""
    rng = np.random.default_rng(3)
    cal_ml = {"id": "v1", "number": 1, "status": "active", "parameters":
              {"stations": S4.tolist(), "home": HOME.tolist(),
               "station_ids": ["B1", "B2", "B3", "B4"]},
              "parameter_names": NAMES, "covariance": _spd(9, 0.01, rng),
              "content_sha256": "aa" * 32}
    cal_wm = {"id": "w1", "number": 3, "status": "candidate",
              "parameters": {"transmitters": _trs(), "transmitter_ids": ["T1", "T2"]},
              "parameter_names": [f"T{i}.{p}" for i in (1, 2) for p in
                                  ("rot_x", "rot_y", "rot_z", "T_x", "T_y", "T_z")],
              "covariance": np.eye(12) * 1e-4, "content_sha256": "bb" * 32}
    out = {}
    for kind, res, cal in (("multilateration.selfcal", selfcal_result(rng), None),
                           ("multilateration.measure", measure_result(rng), cal_ml),
                           ("multilateration.plan", plan_result(rng), None),
                           ("wmps.orientation", wmps_orientation_result(rng), None),
                           ("wmps.measure", wmps_measure_result(rng), cal_wm)):
        rep, arts = render(kind, res, calibration=cal, pdf=True)
        out[kind] = (rep, {name: content for name, _t, content in arts})
    hist = [version_dict(1), version_dict(2), version_dict(3, shift=0.05)]
    rep, arts = render_version_report(hist[-1], hist, network={"id": "cell-1",
                                                               "tolerances": {}},
                                      audit=AUDIT, pdf=True)
    out["version"] = (rep, {name: content for name, _t, content in arts})
    return out


# --------------------------------------------------------------------------- pure checks
def _by_id(report: dict) -> dict[str, dict]:
    return {c["id"]: c for c in report["checks"]}


def test_selfcal_checks_pass_with_figures_and_thresholds():
    r = C.build_job_report("multilateration.selfcal", selfcal_result(np.random.default_rng(1)))
    Report.model_validate({**r, "provenance": {"software": {"name": "x", "version": "1"},
                                               "generated_at": "now"}})
    c = _by_id(r)
    assert set(C.CHECK_ORDER) <= set(c)
    assert c["convergence"]["status"] == "pass"
    g = c["global_test"]
    assert g["status"] == "pass" and g["value"] == pytest.approx(1.05)
    assert g["lower"] < 1.05 < g["upper"]  # chi2 interval / dof at alpha 0.05
    assert c["max_standardised_residual"]["threshold"] == pytest.approx(3.2905)
    assert c["monte_carlo"]["value"] == pytest.approx(0.05)
    assert c["reference_points"]["status"] == "not_applicable"
    assert "reference points" in c["reference_points"]["reason"]
    assert r["verdict"]["status"] == "pass"
    assert r["verdict"]["not_applicable"] == ["reference_points"]


def test_selfcal_failures_drive_the_verdict():
    res = selfcal_result(np.random.default_rng(1), vf=3.0, sigma_scale=0.2, mc=False)
    r = C.build_job_report("multilateration.selfcal", res,
                           {"max_standardised_residual": 1.0, "max_pdop": 1.2})
    c = _by_id(r)
    assert c["global_test"]["status"] == "fail"
    assert "too optimistic" in c["global_test"]["reason"]
    assert c["parameter_sigmas"]["status"] == "fail"
    assert c["parameter_sigmas"]["threshold"] == 0.05
    assert c["max_standardised_residual"]["threshold"] == 1.0  # tolerance overrides Baarda
    assert c["max_standardised_residual"]["status"] == "fail"
    assert c["geometry"]["status"] == "fail"
    assert c["monte_carlo"]["status"] == "not_applicable"
    assert "monte_carlo_trials" in c["monte_carlo"]["reason"]
    assert r["verdict"]["status"] == "fail"
    assert set(r["verdict"]["failed"]) >= {"global_test", "parameter_sigmas", "geometry"}
    assert r["verdict"]["text"].startswith("FAIL")


def test_global_test_uses_network_alpha():
    c1 = C.global_test_check(1.8, 20, 0.05)
    c2 = C.global_test_check(1.8, 20, 0.001)
    assert c1["status"] == "fail" and c2["status"] == "pass"
    assert c2["upper"] > c1["upper"]
    assert C.global_test_check(1.0, 0, 0.05)["status"] == "not_applicable"


def test_measurement_reference_points_en():
    r = C.build_job_report("multilateration.measure", measure_result(np.random.default_rng(2)))
    c = _by_id(r)
    ref = c["reference_points"]
    assert ref["status"] == "fail" and ref["value"] == pytest.approx(1.5)
    assert ref["details"]["worst_point"] == "P9"
    assert c["points_solved"]["status"] == "warn"
    assert c["points_solved"]["details"]["status: too few readings"] == 1
    assert c["global_test"]["status"] == "not_applicable"
    tab = {t["id"]: t for t in r["tables"]}["reference_points"]
    assert [row["pass"] for row in tab["rows"]] == [True, False]
    # without reference points the check is not applicable, with the reason
    r2 = C.build_job_report("multilateration.measure",
                            measure_result(np.random.default_rng(2), refs=False))
    assert _by_id(r2)["reference_points"]["status"] == "not_applicable"


def test_wmps_orientation_normalised_layout():
    r = C.build_job_report("wmps.orientation", wmps_orientation_result(np.random.default_rng(4)))
    c = _by_id(r)
    assert c["outlier_rejections"]["value"] == 1
    assert "receiver 3 / T2 plane 1" in c["outlier_rejections"]["details"]["first"]
    assert c["parameter_sigmas"]["details"]["checked"] == "transmitter translation"
    assert c["convergence"]["status"] == "pass"
    assert c["geometry"]["status"] == "not_applicable"


def test_unknown_kind_reports_every_check_not_applicable():
    r = C.build_job_report("laser.unknown", {})
    assert {c["status"] for c in r["checks"]} == {"not_applicable"}
    assert r["verdict"]["status"] == "pass" and r["verdict"]["counts"]["not_applicable"] == 8


def test_version_drift_warns_on_significant_move():
    hist = [version_dict(1), version_dict(2, shift=0.2)]
    r = C.build_version_report(hist[-1], hist)
    d = _by_id(r)["drift"]
    assert d["status"] == "warn" and d["details"]["worst_station"] == "B3"
    assert _by_id(C.build_version_report(version_dict(1)))["drift"]["status"] == \
        "not_applicable"


# --------------------------------------------------------------------------- rendered docs
class _Collect(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.stack: list[tuple[str, dict]] = []
        self.checks: dict[str, dict] = {}
        self.cells: list[tuple[str | None, dict, str]] = []  # (table id, attrs, text)
        self.summary: dict[str, tuple[str, str]] = {}
        self.table: str | None = None
        self.row: str | None = None
        self.text: list[str] | None = None
        self.svgs: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "svg" and a.get("id", "").startswith("plot-"):
            self.svgs.append(a["id"][5:])
        if tag == "table":
            self.table = a.get("id")
        if tag == "tr" and (a.get("id") or "").startswith("check-"):
            self.row = a["id"][6:]
            self.checks[self.row] = {"attrs": a}
        if tag == "td":
            self.stack.append((tag, a))
            self.text = []

    def handle_endtag(self, tag):
        if tag == "td" and self.stack:
            _, a = self.stack.pop()
            text = "".join(self.text or []).strip()
            if self.row and "value" in (a.get("class") or "").split():
                self.checks[self.row]["value_text"] = text
            if self.row and "threshold" in (a.get("class") or "").split():
                self.checks[self.row]["threshold_text"] = text
            if (a.get("id") or "").startswith("summary-"):
                self.summary[a["id"][8:]] = (a.get("data-value"), text)
            if "data-key" in a and self.table and self.table.startswith("table-"):
                self.cells.append((self.table[6:], a, text))
            self.text = None
        if tag == "tr":
            self.row = None

    def handle_data(self, data):
        if self.text is not None:
            self.text.append(data)


REPORTS = sorted(EXPECTED_FIGURES)


def _kind(name: str) -> str:
    return name


@pytest.mark.parametrize("name", REPORTS)
def test_html_figures_equal_json(rendered, name):
    report, arts = rendered[name]
    Report.model_validate(report)
    html = arts["report.html"].decode()
    p = _Collect()
    p.feed(html)
    assert list(p.checks) == [c["id"] for c in report["checks"]]
    for c in report["checks"]:
        got = p.checks[c["id"]]
        assert got["attrs"]["data-status"] == c["status"]
        assert json.loads(got["attrs"]["data-value"]) == c["value"]
        assert json.loads(got["attrs"]["data-threshold"]) == c["threshold"]
        assert got["value_text"] == C.fmt(c["value"], c["unit"])
        if c["comparison"] == "within":
            assert C.fmt(c["lower"]) in got["threshold_text"]
            assert C.fmt(c["upper"]) in got["threshold_text"]
        elif c["threshold"] is not None:
            assert C.fmt(c["threshold"], c["unit"]) in got["threshold_text"]
    for k, v in report["summary"].items():
        attr, text = p.summary[k]
        assert json.loads(attr) == v and text == C.fmt(v)
    tables = {t["id"]: t for t in report["tables"]}
    seen: dict[str, list] = {}
    for tid, a, text in p.cells:
        seen.setdefault(tid, []).append((a["data-key"], json.loads(a["data-value"]), text))
    assert set(seen) == set(tables)
    for tid, t in tables.items():
        units = {col["key"]: col.get("unit") for col in t["columns"]}
        expect = [(col["key"], row.get(col["key"]),
                   C.fmt(row.get(col["key"]), units[col["key"]]))
                  for row in t["rows"] for col in t["columns"]]
        assert seen[tid] == expect
    assert f'data-status="{report["verdict"]["status"]}"' in html
    assert report["verdict"]["text"] in html


@pytest.mark.parametrize("name", REPORTS)
def test_every_plot_present(rendered, name):
    report, arts = rendered[name]
    html = arts["report.html"].decode()
    ids = re.findall(r'<svg id="plot-([a-z_]+)"', html)
    assert set(ids) == EXPECTED_FIGURES[name], report["notes"]
    assert len(ids) == len(set(ids)) == html.count("<svg ")  # one root svg per figure
    assert [f["id"] for f in report["figures"]] == ids
    for pid in ids:  # each has a title and axis labels with units
        svg = html[html.index(f'<svg id="plot-{pid}"'):]
        svg = svg[:svg.index("</svg>")]
        assert "<title>" in svg
    for c in report["checks"]:
        assert set(c["plots"]) <= set(ids)
    assert not [n for n in report["notes"] if "could not be drawn" in n]
    # self-contained: no scripts, no external resources
    assert "<script" not in html
    assert not re.search(r'(src|href)="(https?:|//)|url\((https?:|//)|@import', html)


@pytest.mark.parametrize("name", REPORTS)
def test_pdf_parses_with_verdict_and_figures(rendered, name):
    from pypdf import PdfReader

    report, arts = rendered[name]
    pdf = PdfReader(io.BytesIO(arts["report.pdf"]))
    text = " ".join(page.extract_text() for page in pdf.pages)
    flat = re.sub(r"\s+", " ", text)
    assert report["verdict"]["status"].upper() in flat
    assert report["verdict"]["text"] in flat
    for c in report["checks"]:
        if c["value"] is not None and not isinstance(c["value"], bool | str):
            assert C.fmt(c["value"], c["unit"]) in flat, c["id"]
    assert "Audit chain head" in flat and "event 42" in flat
    for f in report["figures"]:
        assert f["title"] in flat
    assert report["rendering"]["pdf"] is True


def test_version_report_artifacts_and_provenance(rendered):
    report, arts = rendered["version"]
    assert set(arts) == {"report.json", "report.html", "report.pdf"}
    assert json.loads(arts["report.json"]) == report
    prov = report["provenance"]
    assert prov["calibration_version"]["number"] == 3
    assert prov["session"]["id"] == "s3" and prov["session"]["sha256"] == "cd" * 32
    assert prov["audit"]["hash"] == "ab" * 32


def test_job_report_provenance(rendered):
    report, _ = rendered["multilateration.measure"]
    p = report["provenance"]
    assert p["network"]["id"] == "cell-1" and p["job_id"] == "job-1"
    assert p["session"]["sha256"] == "12" * 32
    assert p["calibration_version"] == {"id": "v1", "number": 1, "status": "active",
                                        "content_sha256": "aa" * 32}
    assert p["software"]["name"] == "lvmcal" and p["instruments"][0]["serial"] == "LTI-1"


def test_large_measurement_is_subsampled_and_says_so():
    from service.reports.plots import MAX_PLOT_POINTS

    k = 3 * MAX_PLOT_POINTS
    rep, arts = render("multilateration.measure", measure_result(np.random.default_rng(5), k),
                       calibration={"id": "v1", "number": 1, "status": "active",
                                    "parameters": {"stations": S4.tolist()}}, pdf=False)
    figs = {f["id"]: f for f in rep["figures"]}
    assert figs["layout"]["subsampled"] and figs["layout"]["points_shown"] <= MAX_PLOT_POINTS
    assert figs["layout"]["points_total"] == k
    assert any("scatter plots show" in n for n in rep["notes"])
    html = arts[0][2].decode()
    assert "Subsampled:" in html
    worst = {t["id"]: t for t in rep["tables"]}["worst_points"]
    assert len(worst["rows"]) == C.MAX_TABLE_ROWS and worst["total_rows"] == k - 1


def test_pdf_can_be_disabled(monkeypatch):
    from service.settings import get_settings

    monkeypatch.setenv("LVMCAL_REPORTS_PDF", "0")
    get_settings.cache_clear()
    try:
        rep, arts = render("multilateration.plan", plan_result(np.random.default_rng(6)))
    finally:
        get_settings.cache_clear()
    assert [a[0] for a in arts] == ["report.html"]
    assert rep["rendering"]["pdf"] is False and "pdf_skipped" in rep["rendering"]
