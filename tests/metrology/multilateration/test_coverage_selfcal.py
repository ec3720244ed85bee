"""Honest coverage of self-calibration (issue 10): 1000 independently simulated sessions per
layout; the reported 95 % regions of stations, home point and targets cover 94-96 %.

The sessions are simulated here, without the package's simulation helpers or its 321 frame:
l_ij = |P_j - B_i| - |P_0 - B_i| + N(0, sigma^2), sigma = 0.001 mm.  Truth is expressed in
the 321 frame of the true layout (B1 = 0, B2 on +x, B3 in the xy plane with y3 > 0), which is
the frame the solver reports in.  A station's region is that of its free coordinates (1-3 of
them, depending on the datum), a target's its 3x3 covariance: inside when the Mahalanobis
d^2 <= k^2, k from the result's ``coverage`` (k^2 = d F(0.95; d, dof)).

Measured (seeded, so reproducible; `pytest -q tests/metrology/multilateration/
test_coverage_selfcal.py -s` prints them):  4 x 20 (dof 11) and 6 x 60 (dof 165).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from metrology.multilateration import SelfCalOptions, self_calibrate

SIGMA = 0.001  # mm
N_SESSIONS = 1000
S3 = np.sqrt(3.0)

# the paper's layout: B1..B3 an equilateral triangle (side 3000 mm) in z = 0, B4 below
PAPER_STATIONS = np.array([[0.0, 0.0, 0.0], [3000.0, 0.0, 0.0], [1500.0, 1500.0 * S3, 0.0],
                           [1500.0, 866.0, -1224.7]])
PAPER_HOME = np.array([1500.0, 866.0, 612.4])
PAPER_BOX = (np.array([0.0, 0.0, 500.0]), np.array([3000.0, 3000.0, 3500.0]))

# a 6-station layout of our own: around and below a 4 x 3.5 x 2.5 m working volume, heights
# from -1300 to +400 mm (far from coplanar), given in a frame that is not the 321 frame
SIX_STATIONS = np.array([[-300.0, -200.0, 100.0], [4300.0, -100.0, 400.0],
                         [4200.0, 3800.0, -200.0], [-200.0, 3700.0, 300.0],
                         [2000.0, -900.0, -1300.0], [2100.0, 4500.0, -1100.0]])
SIX_HOME = np.array([2000.0, 1800.0, 1500.0])
SIX_BOX = (np.array([0.0, 0.0, 500.0]), np.array([4000.0, 3500.0, 3000.0]))


def frame321(B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and origin o with x' = R (x - o): B1 -> 0, B2 on +x, B3 in xy (y3 > 0)."""
    ex = (B[1] - B[0]) / np.linalg.norm(B[1] - B[0])
    v = B[2] - B[0]
    ey = v - (v @ ex) * ex
    ey /= np.linalg.norm(ey)
    return np.stack([ex, ey, np.cross(ex, ey)]), B[0]


def simulate(rng: np.random.Generator, B: np.ndarray, P0: np.ndarray, m: int, box
             ) -> tuple[np.ndarray, np.ndarray]:
    T = rng.uniform(box[0], box[1], (m, 3))
    rho = np.sqrt(((T[:, None, :] - B[None]) ** 2).sum(-1))
    rho0 = np.sqrt(((P0 - B) ** 2).sum(-1))
    return T, rho - rho0 + rng.normal(0.0, SIGMA, (m, B.shape[0]))


def run_sessions(B: np.ndarray, P0: np.ndarray, m: int, box, seed: int) -> dict:
    """d^2, dims and the reported k^2 of every station / home / target region."""
    rng = np.random.default_rng(seed)
    R, o = frame321(B)
    Bt, P0t = (B - o) @ R.T, (P0 - o) @ R.T
    n = B.shape[0]
    st_d2, st_dim, st_k2 = [], [], []
    ho_d2, ho_k2 = [], []
    tg_d2, tg_k2 = [], []
    dofs = set()
    for s in range(N_SESSIONS):
        T, L = simulate(rng, B, P0, m, box)
        nominal = B + rng.normal(0.0, 5.0, B.shape)
        home = P0 + rng.normal(0.0, 5.0, 3) if s % 2 else None
        res = self_calibrate(L, SIGMA, nominal=nominal, home=home,
                             options=SelfCalOptions(seed=s))
        assert res.converged
        dofs.add(res.dof)
        cov, names, par = res.covariance, res.parameter_names, res.parameters
        kd = {1: res.coverage["k_1d"], 2: res.coverage["k_2d"], 3: res.coverage["k_3d"]}
        for i in range(n + 1):
            idx = [j for j, nm in enumerate(names) if int(nm[1:]) == i]
            if not idx:
                continue
            true = Bt[i - 1] if i else P0t
            e = par[idx] - np.array([true["xyz".index(names[j][0])] for j in idx])
            d2 = float(e @ np.linalg.solve(cov[np.ix_(idx, idx)], e))
            if i:
                st_d2.append(d2)
                st_dim.append(len(idx))
                st_k2.append(kd[len(idx)] ** 2)
            else:
                ho_d2.append(d2)
                ho_k2.append(kd[3] ** 2)
        e = res.targets - (T - o) @ R.T
        d2 = np.einsum("ki,ki->k", e, np.linalg.solve(res.target_covariances, e[..., None])[..., 0])
        tg_d2.extend(d2.tolist())
        tg_k2.extend([kd[3] ** 2] * m)
    return {"dof": dofs, "stations": (np.array(st_d2), np.array(st_dim), np.array(st_k2)),
            "home": (np.array(ho_d2), np.array(ho_k2)), "targets": (np.array(tg_d2),
                                                                   np.array(tg_k2))}


@pytest.fixture(scope="module")
def paper_sessions() -> dict:
    return run_sessions(PAPER_STATIONS, PAPER_HOME, 20, PAPER_BOX, seed=1)


@pytest.fixture(scope="module")
def six_sessions() -> dict:
    return run_sessions(SIX_STATIONS, SIX_HOME, 60, SIX_BOX, seed=2)


def _coverage(run: dict) -> dict[str, float]:
    sd2, _dim, sk2 = run["stations"]
    hd2, hk2 = run["home"]
    td2, tk2 = run["targets"]
    return {"stations": float(np.mean(sd2 <= sk2)), "home": float(np.mean(hd2 <= hk2)),
            "targets": float(np.mean(td2 <= tk2))}


def _chi2_coverage(run: dict) -> dict[str, float]:
    sd2, dim, _ = run["stations"]
    hd2, _ = run["home"]
    td2, _ = run["targets"]
    return {"stations": float(np.mean(sd2 <= stats.chi2.ppf(0.95, dim))),
            "home": float(np.mean(hd2 <= stats.chi2.ppf(0.95, 3))),
            "targets": float(np.mean(td2 <= stats.chi2.ppf(0.95, 3)))}


def test_paper_layout_95_percent_regions_cover_95_percent(paper_sessions):
    assert paper_sessions["dof"] == {11}
    cov = _coverage(paper_sessions)
    print("\n4 x 20 (dof 11) coverage with F / t factors:", cov)
    for what in ("stations", "targets", "home"):
        assert 0.93 <= cov[what] <= 0.97, (what, cov)


def test_six_by_sixty_layout_95_percent_regions_cover_95_percent(six_sessions):
    assert six_sessions["dof"] == {6 * 60 - (3 * 60 + 3 * 6 - 6 + 3)}
    cov = _coverage(six_sessions)
    print("\n6 x 60 (dof 165) coverage with F / t factors:", cov)
    for what in ("stations", "targets", "home"):
        assert 0.93 <= cov[what] <= 0.97, (what, cov)


def test_chi_square_factors_under_cover_at_dof_11(paper_sessions):
    """The old factors (chi-square quantiles with the s0^2-scaled covariance) would pass
    only about 90 % of truths at dof 11: this test fails if the coverage is not dof-aware."""
    cov = _chi2_coverage(paper_sessions)
    print("\n4 x 20 (dof 11) coverage with chi-square factors:", cov)
    assert cov["stations"] < 0.935 and cov["targets"] < 0.925
    # and the reported factors are the F ones, not the chi-square ones
    _sd2, dim, sk2 = paper_sessions["stations"]
    assert np.allclose(sk2[dim == 3], 3 * stats.f.ppf(0.95, 3, 11))
    assert np.allclose(sk2[dim == 1], stats.t.ppf(0.975, 11) ** 2)
    assert np.allclose(paper_sessions["targets"][1], 3.2806 ** 2, rtol=1e-4)


def test_result_reports_covariances_dof_and_expanded_uncertainties():
    rng = np.random.default_rng(5)
    _T, L = simulate(rng, PAPER_STATIONS, PAPER_HOME, 20, PAPER_BOX)
    res = self_calibrate(L, SIGMA, nominal=PAPER_STATIONS, options=SelfCalOptions(seed=0))
    d = res.to_dict()
    k1, k3 = stats.t.ppf(0.975, 11), np.sqrt(3 * stats.f.ppf(0.95, 3, 11))
    assert d["coverage"]["dof"] == d["dof"] == 11 and d["coverage"]["probability"] == 0.95
    assert d["coverage"]["k_1d"] == pytest.approx(k1) and d["coverage"]["k_3d"] == pytest.approx(k3)
    assert np.allclose(d["target_covariances"], res.target_covariances)
    assert np.shape(d["target_covariances"]) == (20, 3, 3)
    assert np.allclose(d["parameter_expanded_95"], k1 * res.parameter_sigmas)
    assert np.allclose(d["target_expanded_95"], k1 * res.target_sigmas)
    lam = np.linalg.eigvalsh(res.target_covariances)[:, -1]
    assert np.allclose(d["target_radius_95"], k3 * np.sqrt(lam))
    regions = d["station_regions_95"]
    assert [r["station"] for r in regions] == [1, 2, 3, 4, 0]
    assert [r["dims"] for r in regions] == [0, 1, 2, 3, 3]
    assert regions[0]["radius"] is None
    assert regions[1]["k"] == pytest.approx(k1)
    assert regions[3]["k"] == pytest.approx(k3)
    assert regions == res.calibration.station_regions()
    assert res.calibration.coverage_dof == 11
