"""Print a simulated multilateration self-calibration session (JSON) for NETWORK_ID.

The paper's nominal 4-station layout, 20 targets uniform in [0,3000]x[0,3000]x[500,3500] mm,
length noise sigma = 0.001 mm, nominal positions perturbed by up to 200 mm as start values.
The true stations are already in the 3-2-1 frame (B1 at the origin, B2 on +x, B3 in the xy
plane), so the calibration comes out in the frame the stations are written in here.

    python examples/make_selfcal_session.py cell-7 > session.json
"""

from __future__ import annotations

import json
import sys

import numpy as np

STATIONS = np.array([[0.0, 0.0, 0.0], [3000.0, 0.0, 0.0], [1500.0, 2598.076, 0.0],
                     [1500.0, 866.025, -1224.745]])


def true_points(rng: np.random.Generator, m: int = 20) -> np.ndarray:
    """The home point P_0 (row 0) and m targets, uniform in the paper's box (mm)."""
    return np.array([0, 0, 500.0]) + np.array([3000, 3000, 3000.0]) * rng.random((m + 1, 3))


def relative_lengths(points: np.ndarray, home: np.ndarray) -> np.ndarray:
    """l_ij = |P_j - B_i| - |P_0 - B_i| (DESIGN.md section 1), rows = points."""
    d = np.linalg.norm(points[:, None] - STATIONS[None], axis=2)
    return d - np.linalg.norm(home - STATIONS, axis=1)[None]


def main(network_id: str, seed: int = 0, m: int = 20, sigma: float = 0.001) -> dict:
    rng = np.random.default_rng(seed)
    pts = true_points(rng, m)
    lengths = relative_lengths(pts[1:], pts[0]) + rng.normal(0, sigma, (m, 4))
    start = STATIONS + rng.uniform(-200, 200, STATIONS.shape)
    return {
        "network_id": network_id, "kind": "multilateration.selfcal",
        "measured_at": "2026-12-01T08:00:00Z", "operator": "example",
        "units": {"length": "mm", "angle": "rad"},
        "instruments": [{"id": f"B{i + 1}", "serial": f"LTI-{1000 + i}"} for i in range(4)],
        "data": {
            "stations": [{"id": f"B{i + 1}", "nominal": [round(v, 3) for v in start[i]]}
                         for i in range(4)],
            "lengths": lengths.round(6).tolist(),
            "home": [round(v, 1) for v in pts[0] + rng.uniform(-50, 50, 3)],
            "sigma": sigma,
            "options": {"datum": "321", "monte_carlo_trials": 200},
        },
    }


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1] if len(sys.argv) > 1 else "cell-7"), indent=1))
