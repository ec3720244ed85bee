"""Shared fixtures for the wMPS tests."""

from __future__ import annotations

import numpy as np
import pytest

from metrology.wmps import Transmitter
from metrology.wmps.simulate import make_transmitter, ring_network


@pytest.fixture
def ring4() -> list[Transmitter]:
    """Four transmitters around a 6 m x 6 m workspace."""
    return ring_network(4, np.random.default_rng(11))


@pytest.fixture
def pair() -> list[Transmitter]:
    """Two transmitters 4 m apart."""
    return [make_transmitter([0.0, 0.0, 1500.0], 0.4, level=(0.002, -0.001)),
            make_transmitter([4000.0, 0.0, 1450.0], -2.2, level=(-0.001, 0.003))]


def workspace_points(rng: np.random.Generator, k: int) -> np.ndarray:
    """Points in the ring's workspace (mm)."""
    return rng.uniform([1000.0, 1000.0, 300.0], [5000.0, 5000.0, 2500.0], (k, 3))
