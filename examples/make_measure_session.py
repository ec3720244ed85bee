"""Print a simulated multilateration measurement session (JSON) for NETWORK_ID, or write
the next shift's session as a JSON envelope plus a lengths CSV (the multipart upload).

The cell calibrated by ``make_selfcal_session.py`` (same stations, same home point P_0)
measures a wing-jig inspection: 4 tooling balls (TB1-TB4) whose coordinates are known from
the jig's last laser-tracker survey (10 um per axis: the E_n check) and 20 skin points
(SK01-SK20) on a gently curved surface inside the working volume. Each reading is
l_ij = |P_j - B_i| - |P_0 - B_i| plus noise sigma = 0.001 mm. The session uses the network's
active calibration version. In the CSV session SK07's beam to B3 is broken: an empty cell,
a missing reading (never a zero); a point needs all 4 stations, so SK07 gets no position.

    python examples/make_measure_session.py cell-7 > measure.json
    python examples/make_measure_session.py cell-7 --csv examples/   # the shipped CSV files
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from make_selfcal_session import STATIONS, relative_lengths, true_points

HOME = true_points(np.random.default_rng(0))[0]  # the home point of the self-calibration
IDS = [f"B{i + 1}" for i in range(len(STATIONS))]
SURVEY_U = 0.010  # mm, k=1: the tooling balls' survey (laser tracker, about 3 m)
CSV_ORDER = ["B3", "B1", "B4", "B2"]  # CSV columns go by station id, in any order


def jig_points(rng: np.random.Generator, n_skin: int = 20) -> tuple[list[str], np.ndarray]:
    """Tooling balls at the jig's corners and skin points on its surface (mm)."""
    balls = np.array([[600.0, 700.0, 1500.0], [2400.0, 700.0, 1600.0],
                      [2400.0, 2300.0, 2000.0], [600.0, 2300.0, 1900.0]])
    xy = rng.uniform([700.0, 800.0], [2300.0, 2200.0], (n_skin, 2))
    z = 1500.0 + 0.25 * (xy[:, 1] - 700.0) + 1.5e-4 * (xy[:, 0] - 1500.0) ** 2
    ids = [f"TB{i + 1}" for i in range(4)] + [f"SK{i + 1:02d}" for i in range(n_skin)]
    return ids, np.vstack([balls, np.column_stack([xy, z])])


def session(network_id: str, seed: int = 0, sigma: float = 0.001,
            measured_at: str = "2026-12-01T10:00:00Z", broken_beam: bool = False) -> dict:
    rng = np.random.default_rng(100 + seed)
    ids, pts = jig_points(rng)
    lengths = relative_lengths(pts, HOME) + rng.normal(0, sigma, (len(pts), len(STATIONS)))
    rows = lengths.round(6).tolist()
    if broken_beam:  # SK07's beam to B3 broken: no reading (null, never a zero)
        rows[ids.index("SK07")][IDS.index("B3")] = None
    # the tooling balls' certified values (the jig survey, not this session's noise)
    survey = pts[:4] + np.random.default_rng(7).normal(0, SURVEY_U, (4, 3))
    return {
        "network_id": network_id, "kind": "multilateration.measure",
        "measured_at": measured_at, "operator": "mes-cell-7",
        "units": {"length": "mm", "angle": "rad"},
        "reference_artefacts": [{"id": "JIG-7-TB", "kind": "control_points",
                                 "certificate": "JIG-7-2026-11", "uncertainty": SURVEY_U}],
        "data": {
            "calibration_version": "active",
            "station_ids": IDS,
            "lengths": rows,
            "sigma": sigma,
            "point_ids": ids,
            "reference_points": [{"index": i, "coordinates": [round(v, 4) for v in survey[i]],
                                  "uncertainty": SURVEY_U} for i in range(4)],
        },
    }


def write_csv(body: dict, out: Path) -> None:
    """The envelope without ``data.lengths`` and the lengths as CSV (target labels = ids)."""
    data = body["data"]
    envelope = {**body, "data": {k: v for k, v in data.items() if k != "lengths"}}
    (out / "measure_envelope.json").write_text(json.dumps(envelope, indent=1) + "\n")
    cols = [data["station_ids"].index(s) for s in CSV_ORDER]
    lines = [f"# {body['kind']} of {body['network_id']}, {body['measured_at']}: relative "
             "lengths in mm", "# empty cell = no reading", "target," + ",".join(CSV_ORDER)]
    for pid, row in zip(data["point_ids"], data["lengths"], strict=True):
        lines.append(pid + "," + ",".join("" if row[c] is None else f"{row[c]:.6f}"
                                          for c in cols))
    (out / "measure_lengths.csv").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("network", nargs="?", default="cell-7")
    p.add_argument("--csv", type=Path, metavar="DIR",
                   help="write DIR/measure_envelope.json and DIR/measure_lengths.csv (the next "
                        "shift's measurement: seed 1) instead of printing JSON")
    a = p.parse_args()
    if a.csv:
        write_csv(session(a.network, seed=1, measured_at="2026-12-01T15:30:00+01:00",
                          broken_beam=True), a.csv)
    else:
        print(json.dumps(session(a.network), indent=1))
