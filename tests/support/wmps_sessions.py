"""wMPS sessions (wire format) built from the engine's simulator with known truth.

Used by the tests and by scripts/make_examples.py.
"""

from __future__ import annotations

import numpy as np

from metrology.wmps import rotation_to_vector
from metrology.wmps.simulate import RegionalSigma, calibration_scenario, simulate_scans


def _angles(theta: np.ndarray) -> list:
    """(t, 2) scan angles of one receiver -> [[plane 0, plane 1], ...] with null = unseen."""
    return [[None if np.isnan(v) else float(v) for v in pair] for pair in theta]


def orientation_upload(network_id: str, seed: int = 0, n_transmitters: int = 4, *,
                       rng: np.random.Generator | None = None,
                       blunder: tuple[int, int, int, float] | None = None):
    """(scenario, upload) for a calibration from control points with known coordinates.

    ``blunder = (receiver, transmitter, plane, rad)`` adds a gross error to one scan angle.
    """
    rng = np.random.default_rng(seed) if rng is None else rng
    sc = calibration_scenario(rng, n_transmitters=n_transmitters)
    theta = sc.theta.copy()
    if blunder is not None:
        theta[blunder[:3]] += blunder[3]
    c = len(sc.control.receiver)
    sig = np.broadcast_to(np.asarray(sc.control.sigma, float).reshape(c, -1), (c, 3)).max(1)
    ctrl = {int(i): (xyz, s) for i, xyz, s in zip(sc.control.receiver, sc.control.xyz, sig,
                                                   strict=True)}
    receivers = []
    for i, row in enumerate(theta):
        r = {"id": f"R{i}", "angles": _angles(row)}
        if i in ctrl:
            r["control_point"] = {"coordinates": ctrl[i][0].tolist(), "sigma": float(ctrl[i][1])}
        receivers.append(r)
    transmitters = [{"id": f"T{i + 1}", "planes": t.planes.tolist(),
                     "nominal_pose": {"rotation_vector": rotation_to_vector(t.R).tolist(),
                                      "translation": t.T.tolist()}}
                    for i, t in enumerate(sc.transmitters_nominal)]
    body = {"network_id": network_id, "kind": "wmps.orientation",
            "measured_at": "2026-12-02T08:00:00Z", "operator": "test",
            "data": {"transmitters": transmitters, "receivers": receivers,
                     "sigma_angle": float(sc.sigma)}}
    return sc, body


def measure_upload(network_id: str, transmitters, rng: np.random.Generator, *,
                   n_points: int = 30, weighting: str = "dynamic-nearest",
                   reference_points: int = 0, tracker_sigma: float = 0.01):
    """(true points, upload): 3 reference receivers with 40 scans each, region-wise noise.

    The first ``reference_points`` points are also given as reference points, measured by a
    laser tracker with standard uncertainty ``tracker_sigma`` (mm) per axis.
    """
    t = len(transmitters)
    centres = np.array([[1500.0, 1500.0, 800.0], [3000.0, 3500.0, 1200.0],
                        [4500.0, 2000.0, 1600.0]])
    sig = rng.uniform(5e-6, 4e-5, (3, t, 2))
    smap = RegionalSigma(centres, sig)
    scans = simulate_scans(transmitters, centres, smap, rng, n_scans=40)
    pts = centres[np.arange(n_points) % 3] + rng.uniform(-400, 400, (n_points, 3))
    theta = simulate_scans(transmitters, pts, smap, rng)
    body = {"network_id": network_id, "kind": "wmps.measure",
            "measured_at": "2026-12-03T08:00:00Z", "operator": "test",
            "data": {"transmitter_ids": [f"T{i + 1}" for i in range(t)],
                     "references": [{"id": f"REF{i}", "position": centres[i].tolist(),
                                     "scans": [_angles(one) for one in s]}
                                    for i, s in enumerate(scans)],
                     "receivers": [{"id": f"P{i}", "angles": _angles(row)}
                                   for i, row in enumerate(theta)],
                     "weighting": weighting}}
    if reference_points:
        tracker = pts[:reference_points] + rng.normal(0, tracker_sigma, (reference_points, 3))
        body["data"]["reference_points"] = [
            {"index": i, "coordinates": p.tolist(), "uncertainty": tracker_sigma}
            for i, p in enumerate(tracker)]
    return pts, body


# --- an independent forward model (no metrology.wmps code) for the statistics tests --------
def independent_network(rng: np.random.Generator, n: int = 4, *, radius: float = 4000.0,
                        centre=(3000.0, 3000.0), height: float = 1500.0):
    """n transmitters on a ring: (planes (n, 2, 4), R (n, 3, 3), T (n, 3)), p = R X + T.

    Written from DESIGN.md section 2 only: two fans tilted +-30 deg from the vertical, 90 deg
    apart on the head, 1.5 / 1 mm off the axis; heading random, levelling errors ~2 mrad.
    """
    planes, Rs, Ts = [], [], []
    for i in range(n):
        a = 2 * np.pi * i / n + rng.uniform(-0.2, 0.2)
        c = np.array([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a),
                      height + rng.uniform(-300, 300)])
        yaw = rng.uniform(0, 2 * np.pi)
        rx, ry = rng.normal(0, 2e-3, 2)
        cz, sz = np.cos(yaw), np.sin(yaw)
        Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        Ry = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
        Rx = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
        R = Rz @ Ry @ Rx
        fans = []
        for tilt, az, off in ((np.radians(30), 0.0, 1.5), (-np.radians(30), np.pi / 2, -1.0)):
            nrm = np.array([-np.sin(az) * np.cos(tilt), np.cos(az) * np.cos(tilt), np.sin(tilt)])
            fans.append([*nrm, -off])
        planes.append(fans)
        Rs.append(R)
        Ts.append(-R @ c)
    return np.array(planes), np.array(Rs), np.array(Ts)


def independent_angles(planes: np.ndarray, R: np.ndarray, T: np.ndarray, X: np.ndarray
                       ) -> np.ndarray:
    """Noise-free scan angles (k, t, 2) in [0, 2 pi) of points X (k, 3).

    ``[a b c] R_z(theta) p + d = 0`` with p = R X + T: ``u cos + v sin = -(c z + d)``,
    u = a x + b y, v = b x - a y; written as ``rho cos(theta - psi)`` (psi = atan2(v, u)),
    the physical crossing (the fan side, dF/dtheta = -rho sin(theta - psi) > 0) is
    ``theta = psi - arccos(-(c z + d) / rho)``.
    """
    p = np.einsum("tij,kj->kti", R, X) + T[None]  # (k, t, 3)
    x, y, z = p[..., 0:1], p[..., 1:2], p[..., 2:3]
    a, b, c, d = (planes[None, :, :, n] for n in range(4))
    u, v = a * x + b * y, b * x - a * y
    rho = np.hypot(u, v)
    q = -(c * z + d) / rho
    if np.any(np.abs(q) >= 1):
        raise ValueError("a receiver outside a fan's reach")
    return np.mod(np.arctan2(v, u) - np.arccos(q), 2 * np.pi)
