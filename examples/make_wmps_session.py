"""Print a simulated wMPS / iGPS session (JSON) for NETWORK_ID: the orientation calibration
of the transmitters, or a measurement with the calibrated network.

    python examples/make_wmps_session.py orientation hall-2 > orientation.json
    python examples/make_wmps_session.py measure hall-2 > wmeasure.json

The hall (DESIGN.md section 2, the paper's eq. (1)): 4 transmitters on a ring of 4 m radius
around a 5 x 5 x 2.2 m working volume, heads 1.2-1.8 m high, random heading, levelled to
about 2 mrad. Each head carries two fans tilted +-30 deg from the vertical, 90 deg apart,
1.5 / 1.0 mm off the axis. A receiver at global X is at p = R X + T in a transmitter's
frame and sees fan (a, b, c, d) at the scan angle theta where [a b c] R_z(theta) p + d = 0.

* ``orientation``: 12 receivers on control points measured by a laser tracker (20 um per
  axis) and 20 free receivers, one scan each with 10 urad angle noise; receiver R17 is
  hidden from T3 (no reading: null). Nominal poses (start values) are the true ones off by
  0.5 deg and 30 mm (the tape-measure set-up).
* ``measure``: 3 reference receivers at known positions (40 scans each) tell the angle
  noise of each transmitter plane in their region (5-40 urad: intensity profile and
  range); 30 receivers (P00-P29) are positioned with the weights of the nearest reference
  (dynamic weighting); P00-P02 were also measured by the laser tracker (10 um), the E_n
  check. The session uses the network's active calibration version.
"""

from __future__ import annotations

import json
import sys

import numpy as np
from scipy.spatial.transform import Rotation

N_TRANSMITTERS = 4
VOLUME = (np.array([500.0, 500.0, 300.0]), np.array([5500.0, 5500.0, 2500.0]))
N_CONTROL, N_FREE, CONTROL_SIGMA = 12, 20, 0.02


def fan(tilt: float, azimuth: float, offset: float) -> list[float]:
    """(a, b, c, d) of a fan at scan angle 0: the vertical half plane towards ``azimuth``
    tilted by ``tilt`` about that direction, ``offset`` mm off the rotation axis."""
    n = [-np.sin(azimuth) * np.cos(tilt), np.cos(azimuth) * np.cos(tilt), np.sin(tilt)]
    return [*n, -offset]


PLANES = np.array([fan(np.radians(30), 0.0, 1.5), fan(-np.radians(30), np.pi / 2, -1.0)])


def hall(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """True poses: R (t, 3, 3) global -> transmitter, T (t, 3) mm, p = R X + T."""
    Rs, Ts = [], []
    for i in range(N_TRANSMITTERS):
        a = 2 * np.pi * i / N_TRANSMITTERS + rng.uniform(-0.2, 0.2)
        centre = [3000 + 4000 * np.cos(a), 3000 + 4000 * np.sin(a), 1500 + rng.uniform(-300, 300)]
        R = Rotation.from_euler("xyz", [*rng.normal(0, 2e-3, 2), rng.uniform(0, 2 * np.pi)])
        Rs.append(R.as_matrix())
        Ts.append(-R.as_matrix() @ centre)
    return np.array(Rs), np.array(Ts)


def scan_angles(R: np.ndarray, T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Noise-free scan angles (k, t, 2) in [0, 2 pi) of receivers X (k, 3).

    With u = a x + b y, v = b x - a y, rho = hypot(u, v): u cos + v sin = -(c z + d), whose
    crossing on the fan's side is theta = atan2(v, u) - arccos(-(c z + d) / rho)."""
    p = np.einsum("tij,kj->kti", R, X) + T[None]
    x, y, z = (p[..., n:n + 1] for n in range(3))
    a, b, c, d = (PLANES[None, None, :, n] for n in range(4))
    u, v = a * x + b * y, b * x - a * y
    return np.mod(np.arctan2(v, u) - np.arccos(-(c * z + d) / np.hypot(u, v)), 2 * np.pi)


def _pairs(theta: np.ndarray) -> list:
    return [[None if np.isnan(v) else round(float(v), 9) for v in pair] for pair in theta]


def _meta(network_id: str, kind: str, measured_at: str) -> dict:
    return {"network_id": network_id, "kind": kind, "measured_at": measured_at,
            "operator": "mes-hall-2", "units": {"length": "mm", "angle": "rad"},
            "instruments": [{"id": f"T{i + 1}", "serial": f"IGPS-T-{310 + i}"}
                            for i in range(N_TRANSMITTERS)]}


def orientation(network_id: str, seed: int = 0, sigma: float = 1e-5) -> dict:
    rng = np.random.default_rng(seed)
    R, T = hall(rng)
    n = N_CONTROL + N_FREE
    X = rng.uniform(*VOLUME, (n, 3))
    theta = scan_angles(R, T, X) + rng.normal(0, sigma, (n, N_TRANSMITTERS, 2))
    theta[17, 2] = np.nan  # R17 does not see T3
    tracker = X[:N_CONTROL] + rng.normal(0, CONTROL_SIGMA, (N_CONTROL, 3))
    receivers = []
    for i in range(n):
        r = {"id": f"R{i:02d}", "angles": _pairs(theta[i])}
        if i < N_CONTROL:
            r["control_point"] = {"coordinates": [round(v, 4) for v in tracker[i]],
                                  "sigma": CONTROL_SIGMA}
        receivers.append(r)
    transmitters = []
    for i in range(N_TRANSMITTERS):
        dR = Rotation.from_euler("xyz", rng.normal(0, np.radians(0.5), 3)).as_matrix()
        centre = -R[i].T @ T[i] + rng.normal(0, 30, 3)
        Rn = dR @ R[i]
        transmitters.append({"id": f"T{i + 1}", "planes": PLANES.round(12).tolist(),
                             "nominal_pose": {
                                 "rotation_vector": Rotation.from_matrix(Rn).as_rotvec()
                                 .round(6).tolist(),
                                 "translation": (-Rn @ centre).round(2).tolist()}})
    return {**_meta(network_id, "wmps.orientation", "2026-12-02T07:30:00Z"),
            "reference_artefacts": [{"id": "CP-HALL-2", "kind": "control_points",
                                     "certificate": "LT-2026-0917", "uncertainty": 0.02}],
            "data": {"transmitters": transmitters, "receivers": receivers,
                     "sigma_angle": sigma}}


def measure(network_id: str, seed: int = 0, noise_seed: int = 1003) -> dict:
    R, T = hall(np.random.default_rng(seed))  # the hall the orientation calibrated
    rng = np.random.default_rng(noise_seed)  # this session's noise
    centres = np.array([[1500.0, 1500.0, 800.0], [3000.0, 3500.0, 1200.0],
                        [4500.0, 2000.0, 1600.0]])
    region_sigma = rng.uniform(5e-6, 4e-5, (3, N_TRANSMITTERS, 2))  # rad, per plane

    def scans(X: np.ndarray, n: int | None = None) -> np.ndarray:
        near = np.argmin(((X[:, None] - centres[None]) ** 2).sum(-1), axis=1)
        th = scan_angles(R, T, X)
        shape = th.shape if n is None else (len(X), n, *th.shape[1:])
        s = region_sigma[near] if n is None else region_sigma[near][:, None]
        return (th if n is None else th[:, None]) + rng.normal(size=shape) * s

    ref_scans = scans(centres, 40)
    pts = centres[np.arange(30) % 3] + rng.uniform(-400, 400, (30, 3))
    theta = scans(pts)
    tracker = pts[:3] + rng.normal(0, 0.01, (3, 3))
    return {**_meta(network_id, "wmps.measure", "2026-12-02T11:00:00Z"),
            "data": {"calibration_version": "active",
                     "transmitter_ids": [f"T{i + 1}" for i in range(N_TRANSMITTERS)],
                     "references": [{"id": f"REF{i + 1}", "position": centres[i].tolist(),
                                     "scans": [_pairs(one) for one in s]}
                                    for i, s in enumerate(ref_scans)],
                     "receivers": [{"id": f"P{i:02d}", "angles": _pairs(row)}
                                   for i, row in enumerate(theta)],
                     "weighting": "dynamic-nearest",
                     "reference_points": [{"index": i, "coordinates": [round(v, 4) for v in p],
                                           "uncertainty": 0.01}
                                          for i, p in enumerate(tracker)]}}


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "orientation"
    network = sys.argv[2] if len(sys.argv) > 2 else "hall-2"
    make = {"orientation": orientation, "measure": measure}.get(what)
    if make is None:
        sys.exit(f"usage: {sys.argv[0]} orientation|measure [NETWORK_ID]")
    print(json.dumps(make(network), indent=1))
