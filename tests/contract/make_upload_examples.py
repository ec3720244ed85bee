"""Print the literal upload examples of ``service/api/examples.py`` (run once, pasted in).

    .venv/bin/python -m tests.contract.make_upload_examples > /tmp/examples.py

Simulated with fixed seeds from the paper's multilateration layout and the wMPS simulator,
small enough to read in the API docs: a 4-station self-calibration of 16 targets and a
measurement of 4 new points relative to the same home point (network ``cell-7``); a wMPS
orientation of 4 transmitters from 12 control points and 12 free receivers, a dynamically
weighted measurement of 4 receivers with 3 reference receivers of 5 scans each, and a vendor
import of the same 4 transmitters (network ``hall-2``).
"""

from __future__ import annotations

import pprint

import numpy as np

from metrology.wmps import rotation_to_vector
from metrology.wmps.simulate import RegionalSigma, calibration_scenario, simulate_scans

STATIONS = np.array([[0.0, 0.0, 0.0], [3000.0, 0.0, 0.0], [1500.0, 2598.076, 0.0],
                     [1500.0, 866.025, -1224.745]])
NOMINAL = [[0.0, 0.0, 0.0], [3000.0, 0.0, 0.0], [1500.0, 2598.1, 0.0], [1500.0, 866.0, -1224.7]]


def _r(v, nd):
    return None if v is None or np.isnan(v) else round(float(v), nd) + 0.0  # no -0.0


def multilateration(seed: int = 7) -> tuple[dict, dict]:
    rng = np.random.default_rng(seed)
    lo, hi = np.array([0.0, 0.0, 500.0]), np.array([3000.0, 3000.0, 3500.0])
    home = np.array([1500.0, 1200.0, 1500.0])
    pts = lo + (hi - lo) * rng.random((16, 3))
    d0 = np.linalg.norm(home - STATIONS, axis=1)
    lengths = np.linalg.norm(pts[:, None] - STATIONS[None], axis=2) - d0 \
        + rng.normal(0, 0.001, (16, 4))
    selfcal = {
        "network_id": "cell-7", "kind": "multilateration.selfcal",
        "measured_at": "2026-12-01T08:00:00Z", "operator": "J. Smith",
        "units": {"length": "mm", "angle": "rad"},
        "instruments": [{"id": f"B{i + 1}", "serial": f"LTI-{1042 + i}"} for i in range(4)],
        "data": {"stations": [{"id": f"B{i + 1}", "nominal": NOMINAL[i]} for i in range(4)],
                 "lengths": [[_r(v, 4) for v in row] for row in lengths],
                 "home": [1500.0, 1200.0, 1500.0], "sigma": 0.001,
                 "options": {"datum": "321"}}}
    new = np.array([[800.0, 700.0, 1200.0], [2200.0, 900.0, 2000.0],
                    [1500.0, 2000.0, 2600.0], [1000.0, 1600.0, 3100.0]])
    meas = np.linalg.norm(new[:, None] - STATIONS[None], axis=2) - d0 \
        + rng.normal(0, 0.001, (4, 4))
    measure = {
        "network_id": "cell-7", "kind": "multilateration.measure",
        "measured_at": "2026-12-02T09:30:00Z", "operator": "J. Smith",
        "data": {"calibration_version": "active", "station_ids": ["B1", "B2", "B3", "B4"],
                 "lengths": [[_r(v, 4) for v in row] for row in meas], "sigma": 0.001,
                 "point_ids": ["WING-A1", "WING-A2", "WING-B1", "WING-B2"],
                 "reference_points": [{"index": 0, "coordinates": new[0].tolist(),
                                       "uncertainty": 0.005}]}}
    return selfcal, measure


def _angles(theta) -> list:
    return [[_r(v, 8) for v in pair] for pair in theta]


def wmps(seed: int = 3) -> tuple[dict, dict, dict]:
    rng = np.random.default_rng(seed)
    sc = calibration_scenario(rng, n_transmitters=4, n_control=12, n_free=12,
                              sigma_control=0.01)
    ctrl = {int(i): xyz for i, xyz in zip(sc.control.receiver, sc.control.xyz, strict=True)}
    receivers = []
    for i, row in enumerate(sc.theta):
        r = {"id": f"R{i + 1}", "angles": _angles(row)}
        if i in ctrl:
            r["control_point"] = {"coordinates": [_r(v, 3) for v in ctrl[i]],
                                  "sigma": float(np.max(sc.control.sigma))}
        receivers.append(r)
    transmitters = [{"id": f"T{i + 1}", "planes": [[_r(v, 6) for v in p] for p in t.planes],
                     "nominal_pose": {
                         "rotation_vector": [_r(v, 5) for v in rotation_to_vector(t.R)],
                         "translation": [_r(v, 1) for v in t.T]}}
                    for i, t in enumerate(sc.transmitters_nominal)]
    orientation = {
        "network_id": "hall-2", "kind": "wmps.orientation",
        "measured_at": "2026-12-02T08:00:00Z", "operator": "A. Chen",
        "data": {"transmitters": transmitters, "receivers": receivers,
                 "sigma_angle": float(sc.sigma)}}
    trs = sc.transmitters_true
    centres = np.array([[1500.0, 1500.0, 800.0], [3000.0, 3500.0, 1200.0],
                        [4500.0, 2000.0, 1600.0]])
    smap = RegionalSigma(centres, rng.uniform(5e-6, 4e-5, (3, len(trs), 2)))
    scans = simulate_scans(trs, centres, smap, rng, n_scans=5)
    pts = np.array([[1700.0, 1300.0, 900.0], [2900.0, 3300.0, 1400.0],
                    [4300.0, 2200.0, 1500.0], [3000.0, 2500.0, 1100.0]])
    theta = simulate_scans(trs, pts, smap, rng)
    measure = {
        "network_id": "hall-2", "kind": "wmps.measure",
        "measured_at": "2026-12-03T08:00:00Z", "operator": "A. Chen",
        "data": {"calibration_version": "active",
                 "transmitter_ids": [f"T{i + 1}" for i in range(len(trs))],
                 "references": [{"id": f"REF{i + 1}", "position": centres[i].tolist(),
                                 "scans": [_angles(one) for one in s]}
                                for i, s in enumerate(scans)],
                 "receivers": [{"id": f"P{i + 1}", "angles": _angles(row)}
                               for i, row in enumerate(theta)],
                 "weighting": "dynamic-nearest"}}
    imported = {
        "network_id": "hall-2", "kind": "wmps.import",
        "measured_at": "2026-11-28T14:00:00Z", "operator": "A. Chen",
        "data": {"transmitters": [
            {"id": f"T{i + 1}", "planes": [[_r(v, 6) for v in p] for p in t.planes],
             "pose": {"rotation_vector": [_r(v, 7) for v in rotation_to_vector(t.R)],
                      "translation": [_r(v, 3) for v in t.T]},
             "covariance": np.diag([1e-10] * 3 + [1e-4] * 3).tolist()}
            for i, t in enumerate(trs)],
            "covariance_dof": 40,
            "source": {"vendor": "ACME metrology", "certificate_id": "CAL-2026-0042",
                       "calibrated_at": "2026-11-27"},
            "datum": "hall-2 floor grid (vendor calibration frame)"}}
    return orientation, measure, imported


def main() -> None:
    selfcal, measure = multilateration()
    orientation, wmeasure, imported = wmps()
    for name, value in (("SELFCAL", selfcal), ("MEASURE", measure),
                        ("WMPS_ORIENTATION", orientation), ("WMPS_MEASURE", wmeasure),
                        ("WMPS_IMPORT", imported)):
        print(f"{name} = {pprint.pformat(value, width=96, sort_dicts=False, compact=True)}\n")


if __name__ == "__main__":
    main()
