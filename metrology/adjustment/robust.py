"""Robust re-weighting for iteratively re-weighted least squares (IRLS).

Residuals are normalised before weighting: z = v / (sigma * sqrt(r)) (Baarda's w)
or z = v / sigma; the factor returned multiplies the a-priori weight 1/sigma^2.
"""

from __future__ import annotations

import numpy as np


def huber_weights(z: np.ndarray, k: float = 1.5) -> np.ndarray:
    """Huber IRLS weight factors: 1 for |z| <= k, k/|z| beyond (NaN z -> 1).

    ``z`` dimensionless normalised residuals, ``k`` the tuning constant in the same
    unit (1.345-2 typical; 1.5 by default). Returns an array of z's shape in (0, 1].
    """
    z = np.abs(np.asarray(z, float))
    out = np.ones(z.shape)
    big = np.isfinite(z) & (z > k)
    out[big] = k / z[big]
    return out


def huber_rho(z: np.ndarray, k: float = 1.5) -> np.ndarray:
    """Huber loss rho(z): z^2/2 inside [-k, k], k|z| - k^2/2 outside (dimensionless)."""
    a = np.abs(np.asarray(z, float))
    return np.where(a <= k, 0.5 * a * a, k * a - 0.5 * k * k)
