"""Shared fixtures: the paper's nominal layout and helpers to express truth in the 321 frame."""

from __future__ import annotations

import numpy as np
import pytest

from metrology.multilateration.model import frame_321, free_columns, pack
from metrology.multilateration.simulate import paper_layout


def truth_params(stations: np.ndarray, home: np.ndarray) -> np.ndarray:
    """System parameters of the 321 datum for a true layout (any frame)."""
    R, t = frame_321(stations)
    S = (stations - t) @ R.T
    H = (home - t) @ R.T
    return pack(S, H)[free_columns(len(stations), "321")]


def to_321(stations: np.ndarray, X: np.ndarray) -> np.ndarray:
    R, t = frame_321(stations)
    return (X - t) @ R.T


@pytest.fixture
def paper() -> tuple[np.ndarray, np.ndarray]:
    return paper_layout()
