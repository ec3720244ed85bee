"""Simulation helpers: the paper's nominal layout, random targets, noisy lengths (mm).

The nominal configuration of Lin et al. (2002), Table 1: B1 at the origin, B2 on +x,
B3 in the xy plane, B4 below it so that all four stations are at the same distance
(1837.117 mm) from the home point P0 = (1500, 866.025, 612.372), which is the optimal
(PDOP = 1.5) point.  Exact values: y3 = 1500 sqrt(3), y4 = 1500/sqrt(3),
z4 = -3000/sqrt(6) = -1224.745, z0 = 1500/sqrt(6) = 612.372.
"""

from __future__ import annotations

import numpy as np

#: the paper's target volume [0, 3000] x [0, 3000] x [500, 3500] mm
PAPER_BOX = (np.array([0.0, 0.0, 500.0]), np.array([3000.0, 3000.0, 3500.0]))
PAPER_Z4 = -3000.0 / np.sqrt(6.0)


def paper_layout(z4: float = PAPER_Z4) -> tuple[np.ndarray, np.ndarray]:
    """Stations (4, 3) and home (3,) of Table 1; ``z4`` varies B4's height (Table 2)."""
    s3 = np.sqrt(3.0)
    stations = np.array([[0.0, 0.0, 0.0],
                         [3000.0, 0.0, 0.0],
                         [1500.0, 1500.0 * s3, 0.0],
                         [1500.0, 1500.0 / s3, float(z4)]])
    home = np.array([1500.0, 1500.0 / s3, 1500.0 / np.sqrt(6.0)])
    return stations, home


def ring_layout(n: int, radius: float = 2500.0, centre: tuple[float, float, float] = (
        1500.0, 1500.0, 2000.0), heights: tuple[float, float] = (-900.0, 900.0)
                ) -> np.ndarray:
    """n stations on a ring around ``centre`` at alternating heights (non-coplanar), then
    expressed in the 321 frame is up to the solver; returns (n, 3) mm."""
    ang = 2 * np.pi * np.arange(n) / n
    h = np.where(np.arange(n) % 2 == 0, heights[0], heights[1])
    c = np.asarray(centre, float)
    return np.stack([c[0] + radius * np.cos(ang), c[1] + radius * np.sin(ang), c[2] + h], -1)


def random_targets(m: int, rng: np.random.Generator, box: tuple[np.ndarray, np.ndarray] =
                   PAPER_BOX, batch: tuple[int, ...] = ()) -> np.ndarray:
    """m targets uniform in ``box`` = (lo (3,), hi (3,)) mm; shape (*batch, m, 3)."""
    lo, hi = (np.asarray(v, float) for v in box)
    return lo + (hi - lo) * rng.random((*batch, m, 3))


def exact_lengths(stations: np.ndarray, home: np.ndarray, targets: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(relative lengths (..., m, n), absolute distances (..., m, n)) without noise, mm."""
    d = np.linalg.norm(targets[..., :, None, :] - stations[..., None, :, :], axis=-1)
    d0 = np.linalg.norm(home[..., None, :] - stations, axis=-1)
    return d - d0[..., None, :], d


def simulate_lengths(stations: np.ndarray, home: np.ndarray, targets: np.ndarray, sigma: float,
                     rng: np.random.Generator, absolute_sigma: float | None = None
                     ) -> tuple[np.ndarray, np.ndarray | None]:
    """Noisy relative lengths (and absolute distances if ``absolute_sigma`` is given).

    Gaussian noise N(0, sigma^2) (sigma in mm) on each reading, independent.
    """
    rel, absd = exact_lengths(stations, home, targets)
    rel = rel + sigma * rng.standard_normal(rel.shape)
    if absolute_sigma is None:
        return rel, None
    return rel, absd + absolute_sigma * rng.standard_normal(absd.shape)


def perturb(x: np.ndarray, amount: float, rng: np.random.Generator) -> np.ndarray:
    """x + uniform(-amount, amount) on every coordinate (the paper's +-200 mm starts)."""
    x = np.asarray(x, float)
    return x + rng.uniform(-amount, amount, x.shape)
