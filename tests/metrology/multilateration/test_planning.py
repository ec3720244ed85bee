"""Layout planning: Table 2 (sum of variances vs z4) from the linearised covariance."""

from __future__ import annotations

import numpy as np
import pytest

from metrology.errors import GeometryError
from metrology.multilateration import plan_layout
from metrology.multilateration.simulate import PAPER_Z4, paper_layout, random_targets

SIGMA = 0.001
Z4 = [-4000, -3000, -2000, PAPER_Z4, -500, -200, -100, -50, 50, 100, 200, 500]
PAPER_TABLE2 = [0.0083, 0.0044, 0.0025, 0.0020, 0.0022, 0.0038, 0.0099, 0.0354, 0.0391,
                0.0116, 0.0044, 0.0023]


@pytest.fixture(scope="module")
def sweep():
    rng = np.random.default_rng(2002)
    sets = random_targets(20, rng, batch=(100,))
    out = {}
    for z4 in Z4:
        S, H = paper_layout(z4)
        out[z4] = np.median([plan_layout(S, T, SIGMA, home=H, grid_shape=None)
                             .sum_of_variances for T in sets])
    return out


def test_table2_minimum_near_nominal(sweep):
    neg = [z for z in Z4 if z < 0]
    best = min(neg, key=lambda z: sweep[z])
    assert best == PAPER_Z4
    assert 0.0012 < sweep[PAPER_Z4] < 0.003  # paper: 0.0020 mm^2
    # flat near the nominal, sharp rise towards the coplanar layout
    assert sweep[-2000] < 1.3 * sweep[PAPER_Z4]
    assert sweep[-50] > 8 * sweep[PAPER_Z4]
    assert sweep[50] > 8 * sweep[PAPER_Z4]
    assert sweep[-100] > 3 * sweep[PAPER_Z4]
    # same shape as the paper's Monte Carlo: every value within a factor 2
    ratio = np.array([sweep[z] for z in Z4]) / np.array(PAPER_TABLE2)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_plan_fields_and_pdop_map():
    rng = np.random.default_rng(1)
    S, H = paper_layout()
    T = random_targets(20, rng)
    pl = plan_layout(S, T, SIGMA, home=H, grid_shape=(5, 5, 5))
    assert pl.parameter_names[0] == "x2" and len(pl.parameter_sigmas) == 9
    assert pl.pdop_map.values.shape == (5, 5, 5)
    assert pl.sum_of_variances == pytest.approx(np.sum(pl.parameter_sigmas ** 2))
    assert pl.dof == 11
    d = pl.to_dict()
    assert len(d["pdop_map"]["values"]) == 5
    free = plan_layout(S, T, SIGMA, home=H, datum="free", grid_shape=None)
    assert len(free.parameter_names) == 15


def test_coplanar_plan_raises():
    rng = np.random.default_rng(1)
    S, H = paper_layout(0.0)
    with pytest.raises(GeometryError, match="singular"):
        plan_layout(S, random_targets(20, rng), SIGMA, home=H, grid_shape=None)
