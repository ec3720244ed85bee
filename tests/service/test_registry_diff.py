"""Diff and drift: no false alarm on an unchanged network, a 5-sigma move is flagged."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.registry.diff import compare, extract
from tests.service.test_registry_support import (
    NAMES_321,
    NOMINAL_STATIONS,
    add_version,
    calibration_from,
    noisy,
    plausible_covariance,
    selfcal,
)

BASE = "/v1/networks/cell-1/versions"


def _ex(calib):
    return extract(calib.kind, calib.parameters, calib.parameter_names, calib.covariance,
                   calib.datum)


def _moved(truth: np.ndarray, cov_a: np.ndarray, cov_b: np.ndarray, station: int,
           k_sigma: float, direction=(1.0, 1.0, 1.0)) -> np.ndarray:
    """``truth`` with station ``station`` (0-based, non-datum) moved k sigma along direction;
    sigma = the combined uncertainty of the change along it."""
    cols = [NAMES_321.index(f"{c}{station + 1}") for c in "xyz"]
    C = (cov_a + cov_b)[np.ix_(cols, cols)]
    e = np.asarray(direction, float) / np.linalg.norm(direction)
    out = truth.copy()
    out[station] += k_sigma * math.sqrt(e @ C @ e) * e
    return out


def test_per_parameter_change_uncertainty_and_z():
    rng = np.random.default_rng(11)
    ca, cb = plausible_covariance(rng), plausible_covariance(rng)
    a = calibration_from(noisy(NOMINAL_STATIONS, ca, rng)[0], ca)
    b = calibration_from(noisy(NOMINAL_STATIONS, cb, rng)[0], cb)
    res = compare(_ex(a), _ex(b))
    p = {(x["station"], x["component"]): x for x in res["parameters"]}
    y3 = p[("B3", "y")]
    j = NAMES_321.index("y3")
    change = b.parameters["stations"][2][1] - a.parameters["stations"][2][1]
    assert y3["change"] == pytest.approx(change)
    assert y3["u_change"] == pytest.approx(math.sqrt(ca[j, j] + cb[j, j]))
    assert y3["z"] == pytest.approx(change / y3["u_change"])
    z1 = p[("B1", "z")]  # fixed by the 3-2-1 datum: no variance, no z
    assert z1["fixed"] and z1["u_change"] == 0.0 and z1["z"] is None and z1["name"] is None
    st = {s["station"]: s for s in res["stations"]}
    assert st["B4"]["dof"] == 3 and st["B3"]["dof"] == 2 and st["B2"]["dof"] == 1
    assert st["B1"]["dof"] == 0 and not st["B1"]["tested"]
    assert not st["home"]["tested"]  # P0 is per session
    assert res["stations_tested"] == 3 and res["alpha_per_station"] == pytest.approx(0.05 / 3)
    # the Mahalanobis distance of B4 by hand
    cols = [NAMES_321.index(n) for n in ("x4", "y4", "z4")]
    d = np.array(b.parameters["stations"][3]) - np.array(a.parameters["stations"][3])
    C = (ca + cb)[np.ix_(cols, cols)]
    assert st["B4"]["mahalanobis"] == pytest.approx(d @ np.linalg.solve(C, d))


def test_unchanged_network_flags_nothing_and_five_sigma_move_is_flagged():
    rng = np.random.default_rng(5)
    ca, cb = plausible_covariance(rng), plausible_covariance(rng)
    a = calibration_from(noisy(NOMINAL_STATIONS, ca, rng)[0], ca)
    same = calibration_from(noisy(NOMINAL_STATIONS, cb, rng)[0], cb)
    res = compare(_ex(a), _ex(same))
    assert res["flagged_stations"] == [] and not res["drift_detected"]
    assert not res["global_test"]["significant"]
    moved = _moved(NOMINAL_STATIONS, ca, cb, 3, 5.0)
    b = calibration_from(noisy(moved, cb, rng)[0], cb)
    res = compare(_ex(a), _ex(b))
    assert res["flagged_stations"] == ["B4"] and res["drift_detected"]
    assert res["global_test"]["significant"]


def test_family_wise_false_alarm_rate_and_power():
    """Bonferroni keeps P(any station flagged | nothing moved) <= alpha; 5 sigma is seen."""
    rng = np.random.default_rng(2024)
    trials, false_alarms, hits = 300, 0, 0
    for _ in range(trials):
        ca, cb = plausible_covariance(rng), plausible_covariance(rng)
        a = calibration_from(noisy(NOMINAL_STATIONS, ca, rng)[0], ca)
        b = calibration_from(noisy(NOMINAL_STATIONS, cb, rng)[0], cb)
        false_alarms += compare(_ex(a), _ex(b))["drift_detected"]
        m = calibration_from(noisy(_moved(NOMINAL_STATIONS, ca, cb, 3, 5.0,
                                          rng.normal(size=3)), cb, rng)[0], cb)
        hits += "B4" in compare(_ex(a), _ex(m))["flagged_stations"]
    assert false_alarms / trials < 0.05 + 0.03  # binomial slack (sd ~ 0.0126)
    assert false_alarms > 0  # the test is not trivially silent
    assert hits / trials > 0.95


def test_wmps_transmitter_rotation_is_flagged_by_parameter_names():
    from scipy.spatial.transform import Rotation

    ids = ["T1", "T2", "T3"]
    names = [f"{t}.{p}" for t in ids for p in ("rot_x", "rot_y", "rot_z", "T_x", "T_y", "T_z")]
    sig = np.tile([2e-5, 2e-5, 2e-5, 0.02, 0.02, 0.02], 3)
    C = np.diag(sig**2)
    C[:6, :6] = 0.0  # T1 fixed: the datum

    def params(rot_t2: np.ndarray) -> dict:
        trs = []
        for k in range(3):
            R = Rotation.from_rotvec([0.1 * k, 0.2, 0.3]).as_matrix()
            if k == 1:
                R = Rotation.from_rotvec(rot_t2).as_matrix() @ R
            trs.append({"R": R.tolist(), "T": [1000.0 * k, 0.0, 0.0], "planes": [[0, 0, 1, 0]]})
        return {"transmitter_ids": ids, "transmitters": trs}

    a = extract("wmps.orientation", params(np.zeros(3)), names, C)
    same = extract("wmps.orientation", params(np.array([1e-5, 0, 0])), names, C)
    res = compare(a, same)
    assert res["flagged_stations"] == [] and res["stations_tested"] == 2
    moved = extract("wmps.orientation", params(np.array([0, 0, 5 * math.sqrt(2) * 2e-5 * 1.2])),
                    names, C)
    res = compare(a, moved)
    assert res["flagged_stations"] == ["T2"]
    rz = next(p for p in res["parameters"] if p["name"] == "T2.rot_z")
    assert rz["change"] == pytest.approx(5 * math.sqrt(2) * 2e-5 * 1.2, rel=1e-6)
    assert rz["value_from"] is None  # a rotation has no scalar value, only a change


def test_generic_layout_groups_by_parameter_names():
    names = ["S1.a", "S1.b", "S2.a", "S2.b"]
    C = np.eye(4) * 0.01
    a = extract("other", {"values": [0.0, 0.0, 0.0, 0.0]}, names, C)
    b = extract("other", {"values": {"S1.a": 0.01, "S1.b": 0.0, "S2.a": 1.0, "S2.b": 0.0}},
                names, C)
    res = compare(a, b)
    assert [s["station"] for s in res["stations"]] == ["S1", "S2"]
    assert res["flagged_stations"] == ["S2"]


def test_diff_and_drift_endpoints_from_real_self_calibrations(client, network):
    """Versions from self_calibrate on simulated sessions: 1, 2 unchanged, 3 with B4 moved."""
    rng = np.random.default_rng(42)
    v1, v2 = selfcal(rng), selfcal(rng)
    moved = _moved(NOMINAL_STATIONS, v1.covariance, v2.covariance, 3, 5.0, (0.3, -1.0, 0.5))
    v3 = selfcal(rng, stations=moved)
    for c in (v1, v2, v3):
        add_version(network, c)
    r = client.get(f"{BASE}/diff", params={"from": 1, "to": 2})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["from"]["number"] == 1 and d["to"]["number"] == 2
    assert d["flagged_stations"] == [] and d["correction"] == "bonferroni"
    d = client.get(f"{BASE}/diff", params={"from": 1, "to": 3}).json()
    assert d["flagged_stations"] == ["B4"], d["stations"]
    b4 = next(s for s in d["stations"] if s["station"] == "B4")
    assert b4["p_value"] < d["alpha_per_station"] and b4["distance"] > 3 * b4["u_distance"]
    drift = client.get(f"/v1/networks/{network}/drift").json()
    assert drift["reference"]["number"] == 1
    series = {s["station"]: s for s in drift["stations"]}
    assert [p["number"] for p in series["B4"]["points"]] == [1, 2, 3]
    assert [p["significant"] for p in series["B4"]["points"]] == [False, False, True]
    assert series["B4"]["drift_detected"] and not series["B2"]["drift_detected"]
    assert series["B4"]["points"][0]["distance"] == 0.0
    # errors: unknown version, bad alpha
    assert client.get(f"{BASE}/diff", params={"from": 1, "to": 9}).status_code == 404
    assert client.get(f"{BASE}/diff", params={"from": 1, "to": 2, "alpha": 2}
                      ).status_code == 422


def test_dof_of_a_singular_combined_covariance_is_taken_in_its_rank_subspace():
    """A free-network datum leaves C = Ca + Cb singular (rank 18 of 24). For proportional
    parts the Welch-Satterthwaite dof is known in closed form: (sa + sb)^2 /
    (sa^2 / fa + sb^2 / fb), 22 for equal parts of 11 dof each, 19.8 for Ca = 2 Cb."""
    from service.registry.diff import _mahalanobis

    rng = np.random.default_rng(7)
    A = rng.normal(size=(24, 18))
    Q = A @ A.T  # rank 18
    d = A @ rng.normal(size=18)
    for sa, sb, want in ((1.0, 1.0, 22.0), (2.0, 1.0, 9.0 / (4 / 11 + 1 / 11))):
        t2, k, nu = _mahalanobis(d, sa * Q, sb * Q, 11.0, 11.0)
        assert k == 18
        assert nu == pytest.approx(want, rel=1e-9)
        assert t2 == pytest.approx(float(d @ np.linalg.pinv((sa + sb) * Q) @ d), rel=1e-6)
    assert _mahalanobis(d, Q, Q)[2] == float("inf")  # a-priori covariances: chi-square
