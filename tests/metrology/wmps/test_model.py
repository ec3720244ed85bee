"""Forward model, conventions, Jacobians and the fan half-plane (principal branch)."""

from __future__ import annotations

import numpy as np
import pytest

from metrology.errors import DataError
from metrology.wmps import (
    Transmitter,
    forward,
    position,
    rotation_from_angles,
    rotation_from_vector,
    rotation_to_angles,
    rotation_to_vector,
    wrap_2pi,
    wrap_pi,
)
from metrology.wmps.model import affine_maps, evaluate, stack_transmitters
from metrology.wmps.simulate import igps_planes, make_transmitter, ring_network


def Rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_wrap_ranges() -> None:
    a = np.array([-7.0, -np.pi, -1e-18, 0.0, np.pi, 2 * np.pi, 7.0, 100.0, np.nan])
    w = wrap_2pi(a)
    assert np.all((w[:-1] >= 0) & (w[:-1] < 2 * np.pi)) and np.isnan(w[-1])
    r = wrap_pi(a)
    assert np.all((r[:-1] > -np.pi) & (r[:-1] <= np.pi)) and np.isnan(r[-1])
    assert r[1] == pytest.approx(np.pi) and r[4] == pytest.approx(np.pi)
    np.testing.assert_allclose(np.cos(r[:-1]), np.cos(a[:-1]), atol=1e-12)


def test_rotation_helpers_round_trip() -> None:
    rv = np.array([0.3, -0.2, 1.1])
    R = rotation_from_vector(rv)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(rotation_to_vector(R), rv, atol=1e-14)
    ang = np.array([0.01, -0.02, 2.5])
    np.testing.assert_allclose(rotation_to_angles(rotation_from_angles(*ang)), ang, atol=1e-14)
    np.testing.assert_allclose(rotation_from_angles(0, 0, 0.7), Rz(0.7), atol=1e-15)


@pytest.mark.parametrize("quadrant", [0, 1, 2, 3])
@pytest.mark.parametrize("flip", [False, True], ids=["fan-side+", "fan-side-"])
@pytest.mark.parametrize("plane", [0, 1])
def test_forward_and_solver_every_quadrant_and_fan_side(quadrant: int, flip: bool,
                                                        plane: int) -> None:
    """A receiver placed on plane j of transmitter 0 at a chosen scan angle (every quadrant),
    on the fan's half plane, for both fan orientations: the forward model returns that scan
    angle, the plane equation holds, and the solver finds the receiver to machine precision."""
    others = ring_network(3, np.random.default_rng(5))
    tr0 = make_transmitter([3000.0, 3000.0, 1200.0], 0.9, level=(0.003, -0.002),
                           planes=igps_planes(flip=(flip, flip)))
    trs = [tr0, *others]
    theta_star = np.pi / 4 + quadrant * np.pi / 2 + 0.1
    a, b, c, d = tr0.planes[plane]
    n = np.array([a, b, c])
    f = np.cross(n, [0.0, 0.0, 1.0])  # the fan's forward (horizontal, in-plane) direction
    f /= np.linalg.norm(f)
    w = np.cross(n, f)
    w /= np.linalg.norm(w)
    q0 = -d * n / (n @ n) + 2500.0 * f + 400.0 * w  # on plane j at angle 0, on its fan
    assert abs(n @ q0 + d) < 1e-9
    p = Rz(theta_star).T @ q0  # q = R_z(theta) p lies on the plane at angle 0
    X = tr0.R.T @ (p - tr0.T)
    th = forward(trs, X[None])
    assert th[0, 0, plane] == pytest.approx(theta_star, abs=1e-12)
    assert np.all((th >= 0) & (th < 2 * np.pi))
    # every crossing returned is physical: plane equation and the fan's half plane
    for i, tr in enumerate(trs):
        pi_ = tr.R @ X + tr.T
        for j in range(2):
            q = Rz(th[0, i, j]) @ pi_
            nj = tr.planes[j, :3]
            assert abs(nj @ q + tr.planes[j, 3]) < 1e-9
            assert q @ np.cross(nj, [0.0, 0.0, 1.0]) > 0  # dF/dtheta > 0: on the fan
    for method in ("linear", "angle", "angle-fixed"):
        res = position(trs, th, method=method, sigma=1e-5)
        assert res.status[0] == "ok"
        assert np.max(np.abs(res.positions[0] - X)) < 1e-9


def test_other_root_is_not_returned() -> None:
    """Flipping the sign of a plane selects the other crossing pi - arcsin - phi."""
    P = igps_planes()
    t1 = make_transmitter([0, 0, 1000.0], 0.3, planes=P)
    t2 = make_transmitter([0, 0, 1000.0], 0.3, planes=-P)
    X = np.array([[2500.0, 1200.0, 1400.0]])
    th1, th2 = forward([t1], X)[0, 0], forward([t2], X)[0, 0]
    p = t1.R @ X[0] + t1.T
    ev = evaluate(*stack_transmitters([t1]), X)
    u, v, h = ev.u[0], ev.v[0], ev.h[0]
    phi = np.arctan2(u, v)
    root2 = wrap_2pi(np.pi - np.arcsin(-h / np.hypot(u, v)) - phi)
    np.testing.assert_allclose(th2, root2, atol=1e-12)
    assert np.all(np.abs(wrap_pi(th1 - th2)) > 1e-3)
    for j in range(2):
        q = Rz(th2[j]) @ p
        assert q @ np.cross(P[j, :3], [0, 0, 1.0]) < 0  # not on the original fan


def test_coverage_nan() -> None:
    tr = make_transmitter([0, 0, 0.0], 0.0)
    X = np.array([[10.0, 0.0, 5000.0],  # straight above a 30-deg-tilted fan: never crossed
                  [3000.0, 100.0, 200.0],
                  [3000.0, 100.0, 2900.0],  # elevation ~44 deg
                  [30000.0, 0.0, 0.0]])
    th = forward([tr], X)
    assert np.all(np.isnan(th[0])) and np.all(np.isfinite(th[1:]))
    th = forward([tr], X, elevation_limit=np.radians(40), max_range=20000.0)
    assert np.all(np.isfinite(th[1])) and np.all(np.isnan(th[2])) and np.all(np.isnan(th[3]))


def test_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(2)
    trs = ring_network(3, rng)
    X = rng.uniform([1000, 1000, 300], [5000, 5000, 2500], (20, 3))
    P, R, T = stack_transmitters(trs)
    maps = affine_maps(P, R, T)
    ev = evaluate(P, R, T, X, maps)
    J = ev.jac_X(maps)
    e = 1e-3
    Jn = np.stack([(evaluate(P, R, T, X + e * np.eye(3)[i]).theta
                    - evaluate(P, R, T, X - e * np.eye(3)[i]).theta) / (2 * e)
                   for i in range(3)], axis=-1)
    np.testing.assert_allclose(J, Jn, atol=1e-9 * np.abs(J).max())
    Jp = ev.jac_pose(P, R)
    for q in range(6):
        dl = np.zeros(6)
        dl[q] = 1e-6 if q < 3 else 1e-3
        up = evaluate(*stack_transmitters([tr.perturbed(dl) for tr in trs]), X).theta
        dn = evaluate(*stack_transmitters([tr.perturbed(-dl) for tr in trs]), X).theta
        np.testing.assert_allclose((up - dn) / (2 * dl[q]), Jp[..., q],
                                   atol=1e-8 * np.abs(Jp[..., q]).max())


def test_transmitter_validation_and_round_trip() -> None:
    P = igps_planes()
    with pytest.raises(DataError, match="rotation"):
        Transmitter(P, np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(DataError, match="shape"):
        Transmitter(P[:1], np.eye(3), np.zeros(3))
    with pytest.raises(DataError, match="never sweeps"):
        Transmitter(np.array([[0, 0, 1.0, 0], [0, 1, 0.5, 0]]), np.eye(3), np.zeros(3))
    with pytest.raises(DataError, match="non-finite"):
        Transmitter(P, np.eye(3), [0, np.nan, 0])
    tr = make_transmitter([1.0, 2.0, 3.0], 0.3, level=(0.01, 0.02))
    assert Transmitter.from_dict(tr.to_dict()) == tr
    np.testing.assert_allclose(tr.centre, [1.0, 2.0, 3.0], atol=1e-12)
    with pytest.raises(DataError, match="shape"):
        forward([tr], np.zeros((3, 2)))
