"""Simulated sessions with known truth, built independently of the engines under test."""

from __future__ import annotations

import numpy as np

# The paper's nominal layout (DESIGN.md section 1 / Table 1): a regular tetrahedron of
# stations below the working volume, B1 at the origin, z4 = -1224.745 mm.
NOMINAL_STATIONS = np.array([
    [0.0, 0.0, 0.0],
    [3000.0, 0.0, 0.0],
    [1500.0, 2598.076, 0.0],
    [1500.0, 866.025, -1224.745],
])


def selfcal_truth(rng: np.random.Generator, m: int = 20, stations=NOMINAL_STATIONS):
    """(stations, home, targets) in mm: targets uniform in the paper's box."""
    lo, hi = np.array([0.0, 0.0, 500.0]), np.array([3000.0, 3000.0, 3500.0])
    pts = lo + (hi - lo) * rng.random((m + 1, 3))
    return np.asarray(stations, float), pts[0], pts[1:]


def relative_lengths(stations, home, targets, sigma, rng) -> np.ndarray:
    """l_ij = |P_j - B_i| - |P_0 - B_i| + N(0, sigma^2), shape (m, n)."""
    d = np.linalg.norm(targets[:, None, :] - stations[None], axis=2)
    d0 = np.linalg.norm(home - stations, axis=1)
    return d - d0 + rng.normal(0.0, sigma, d.shape)


def selfcal_upload(network_id: str, lengths: np.ndarray, sigma: float, *, nominal=None,
                   home=None, **options) -> dict:
    n = lengths.shape[1]
    stations = [{"id": f"B{i + 1}"} for i in range(n)]
    if nominal is not None:
        for s, p in zip(stations, nominal, strict=True):
            s["nominal"] = [float(v) for v in p]
    rows = [[None if np.isnan(v) else float(v) for v in row] for row in lengths]
    return {
        "network_id": network_id, "kind": "multilateration.selfcal",
        "measured_at": "2026-12-01T08:00:00Z", "operator": "test",
        "instruments": [{"id": s["id"], "serial": f"SN-{k}"} for k, s in enumerate(stations)],
        "data": {"stations": stations, "lengths": rows, "sigma": sigma, "options": options,
                 **({"home": [float(v) for v in home]} if home is not None else {})},
    }
