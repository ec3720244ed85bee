"""PDOP facts of Lin et al. (2002), section 2 (stations on the unit sphere)."""

from __future__ import annotations

import numpy as np
import pytest

from metrology.multilateration import optimal_zone, optimal_zone_on_axis, pdop, pdop_grid

S2, S6 = np.sqrt(2.0), np.sqrt(6.0)
UNIT = np.array([[2 * S2 / 3, 0, 1 / 3], [-S2 / 3, -S6 / 3, 1 / 3], [-S2 / 3, S6 / 3, 1 / 3],
                 [0, 0, 1.0]])


def axis(z):
    z = np.atleast_1d(z)
    return np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=-1)


def test_theta_is_70_53_degrees():
    ang = np.degrees(np.arccos(UNIT[:3, 2]))
    assert np.allclose(ang, 70.5288, atol=1e-3)


def test_centre_is_1_5():
    assert pdop(axis(0.0), UNIT)[0] == pytest.approx(1.5, abs=1e-12)


def test_z_axis_extrema():
    z = np.linspace(-0.1, 0.8, 90001)
    f = pdop(axis(z), UNIT)
    inner = (z > 0.1) & (z < 0.6)
    zmax = z[inner][np.argmax(f[inner])]
    assert zmax == pytest.approx(1 / 3, abs=1e-4)
    assert f[inner].max() == pytest.approx(1.5275, abs=5e-5)
    lo = (z > -0.1) & (z < 0.2)
    hi = (z > 0.5) & (z < 0.8)
    assert z[lo][np.argmin(f[lo])] == pytest.approx(0.0, abs=1e-4)
    assert z[hi][np.argmin(f[hi])] == pytest.approx(2 / 3, abs=1e-4)
    assert f[hi].min() == pytest.approx(1.5, abs=1e-9)


def test_optimal_zone_on_axis_recomputed():
    zone = optimal_zone_on_axis(UNIT, 1.5275)
    a, b = zone.interval
    assert a == pytest.approx(-0.1936, abs=2e-4)
    assert b == pytest.approx(0.8602, abs=2e-4)
    # the paper prints 0.821, which is inside the zone, not its edge
    assert pdop(axis(0.821), UNIT)[0] < 1.5275 - 0.005
    auto = optimal_zone_on_axis(UNIT)
    assert auto.threshold == pytest.approx(np.sqrt(7 / 3), rel=1e-9)
    assert auto.interval[1] == pytest.approx(0.8604, abs=3e-4)


def test_pdop_is_scale_and_translation_invariant():
    rng = np.random.default_rng(3)
    P = rng.uniform(-0.3, 0.3, (50, 3))
    base = pdop(P, UNIT)
    assert np.allclose(pdop(P * 1000 + 7, UNIT * 1000 + 7), base, rtol=1e-10)


def test_off_axis_is_worse_in_a_plane():
    g = pdop_grid(UNIT, np.linspace(-0.3, 0.3, 7), np.linspace(-0.3, 0.3, 7), 0.2)
    assert g.values.shape == (7, 7, 1)
    assert np.unravel_index(np.argmin(g.values), g.values.shape)[:2] == (3, 3)


def test_grid_zone_extents():
    g = pdop_grid(UNIT, box=(np.array([-0.4, -0.4, -0.4]), np.array([0.4, 0.4, 0.9])),
                  shape=(17, 17, 27))
    zone = optimal_zone(UNIT, 1.5275, g)
    assert zone.mask.any()
    assert zone.lower[2] == pytest.approx(-0.1936, abs=0.06)
    assert zone.upper[2] == pytest.approx(0.8602, abs=0.06)
    assert 0 < zone.fraction < 0.5


def test_coplanar_directions_are_infinite():
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]])
    assert np.isinf(pdop(np.array([[0.3, 0.4, 0.0]]), flat)[0])
