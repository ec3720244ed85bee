"""The self-calibration checks that guard production: the target set's geometry (median
PDOP, so a sound calibration of the paper's layout passes and a target set bunched in
one place fails) and the engine's integrity flags (handedness, snooping limits)."""

from __future__ import annotations

import numpy as np

from service.reports import checks as C
from tests.service.test_reports import S4, selfcal_result


def _by_id(r):
    return {c["id"]: c for c in r["checks"]}


def _report(res, tol=None):
    return C.build_job_report("multilateration.selfcal", res, tol)


def test_paper_layouts_pass_geometry_with_default_tolerance():
    # 200 random 20-target sets of the paper's box: the largest target PDOP exceeds 3 in
    # most of them, the median never does -> the default max_pdop = 3 passes them all
    rng = np.random.default_rng(5)
    over_max, failed = 0, 0
    for _ in range(200):
        res = selfcal_result(rng)
        pd = np.asarray(res["pdop"])
        over_max += pd.max() > 3.0
        failed += _by_id(_report(res))["geometry"]["status"] != "pass"
    assert over_max > 50  # the old "largest PDOP" rule would have failed these
    assert failed == 0


def test_a_target_set_bunched_away_from_the_network_fails_geometry():
    # all targets in one 1 m cube 4 m beside the network: every direction alike
    rng = np.random.default_rng(6)
    res = selfcal_result(rng)
    T = np.array([6000, 6000, 0.0]) + rng.random((20, 3)) * 1000
    res["targets"] = T.tolist()
    res["pdop"] = C.pdop_values(T, S4).tolist()
    g = _by_id(_report(res))["geometry"]
    assert g["status"] == "fail", g
    assert g["value"] == np.median(res["pdop"])


def test_integrity_flags_drive_the_verdict():
    rng = np.random.default_rng(7)
    res = selfcal_result(rng)
    assert _by_id(_report(res))["solution_integrity"]["status"] == "pass"
    res["flags"] = [{"code": "many_rejections", "severity": "warn", "message": "6 removals"}]
    r = _report(res)
    assert _by_id(r)["solution_integrity"]["status"] == "warn"
    assert r["verdict"]["status"] == "pass" and "solution_integrity" in r["verdict"]["warnings"]
    res["flags"].append({"code": "handedness_undecided", "severity": "fail",
                         "message": "the nominal does not decide the handedness"})
    res["handedness"] = {"decided": False, "sign": -1, "evidence": 0.4}
    r = _report(res)
    c = _by_id(r)["solution_integrity"]
    assert c["status"] == "fail" and "handedness_undecided" in c["reason"]
    assert c["details"]["handedness_decided"] is False
    assert r["verdict"]["status"] == "fail"
