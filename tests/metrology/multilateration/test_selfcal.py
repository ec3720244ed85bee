"""Self-calibration: Table 1 setup, ground-truth networks, gross errors, wrong minima,
degenerate sessions, serialisation."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy import stats

from metrology.errors import DataError, GeometryError
from metrology.multilateration import (
    MultilaterationCalibration,
    SelfCalOptions,
    self_calibrate,
)
from metrology.multilateration.simulate import (
    paper_layout,
    perturb,
    random_targets,
    ring_layout,
    simulate_lengths,
)

from .conftest import to_321, truth_params

SIGMA = 0.001  # mm


def _session(seed, stations=None, home=None, m=20, absolute_sigma=None):
    rng = np.random.default_rng(seed)
    if stations is None:
        stations, home = paper_layout()
    T = random_targets(m, rng)
    L, A = simulate_lengths(stations, home, T, SIGMA, rng, absolute_sigma)
    return rng, stations, home, T, L, A


def _normalised_chi2(res, truth):
    err = res.parameters - truth
    return float(err @ np.linalg.solve(res.covariance_apriori, err))


def test_table1_converges_from_200mm_starts():
    """The paper's test: 20 targets, sigma 1 um, starts truth +- 200 mm (uniform)."""
    chi2 = []
    for seed in range(10):
        rng, S, H, _T, L, _ = _session(seed)
        res = self_calibrate(L, SIGMA, nominal=perturb(S, 200, rng), home=perturb(H, 200, rng))
        assert res.converged, res.message
        assert res.parameter_names == ("x2", "x3", "y3", "x4", "y4", "z4", "x0", "y0", "z0")
        assert res.dof == 20 * 4 - 60 - 9
        chi2.append(_normalised_chi2(res, truth_params(S, H)))
        assert res.stations[3, 2] < 0  # handedness of the nominal kept
    # 10 x chi2(9): sum ~ chi2(90); a wrong solution would give astronomically large values
    assert sum(chi2) < stats.chi2.ppf(0.999, 90)


def test_table1_sigma_size():
    """Linearised sigmas of one session are of Table 1's size (0.006-0.023 mm)."""
    sig = []
    for seed in range(20):
        rng, S, H, _T, L, _ = _session(100 + seed)
        res = self_calibrate(L, SIGMA, nominal=perturb(S, 200, rng), home=perturb(H, 200, rng))
        sig.append(np.sqrt(np.diag(res.covariance_apriori)))
    rms = np.sqrt(np.mean(np.square(sig), axis=0))
    assert np.all(rms > 0.004) and np.all(rms < 0.04), rms
    assert 0.010 < rms.mean() < 0.022  # paper: mean of Table 1 sigmas 0.0142 mm
    # ~ 20x the single-beam error, as the paper says
    assert 10 < rms.max() / SIGMA < 40


def test_result_fields_and_json():
    rng, S, H, _T, L, _ = _session(7)
    L[2, 1] = np.nan  # a missing reading is allowed
    res = self_calibrate(L, SIGMA, nominal=perturb(S, 200, rng), home=perturb(H, 200, rng))
    d = res.to_dict()
    json.dumps(d)  # plain JSON
    for key in ("status", "converged", "message", "termination", "iterations", "datum",
                "stations", "home", "dead_paths", "targets", "target_sigmas",
                "parameter_names", "parameters", "parameter_sigmas", "covariance",
                "variance_factor", "dof", "global_test", "residuals",
                "standardised_residuals", "redundancy", "alpha", "critical_value",
                "max_standardised_residual", "rejected", "convergence", "monte_carlo",
                "pdop", "n_observations"):
        assert key in d, key
    assert d["residuals"][2][1] is None
    assert d["n_observations"] == 79
    assert res.dof == 79 - 69
    # redundancy numbers sum to the degrees of freedom
    assert np.nansum(res.redundancy) == pytest.approx(res.dof, abs=1e-6)
    assert res.dead_paths == pytest.approx(np.linalg.norm(res.home - res.stations, axis=1))
    assert res.target_covariances.shape == (20, 3, 3)
    assert np.all(np.isfinite(res.target_pdop)) and res.target_pdop.min() > 1
    assert d["convergence"][-1]["cost"] == pytest.approx(res.global_test.statistic, rel=1e-6)
    assert set(d["global_test"]) == {"variance_factor", "dof", "statistic", "lower", "upper",
                                     "alpha", "passed"}


def test_calibration_round_trip():
    rng, S, H, _T, L, _ = _session(8)
    res = self_calibrate(L, SIGMA, nominal=perturb(S, 200, rng), home=perturb(H, 200, rng))
    cal = res.calibration
    d = json.loads(json.dumps(cal.to_dict()))
    back = MultilaterationCalibration.from_dict(d)
    assert back.to_dict() == cal.to_dict()
    for f in ("stations", "home", "dead_paths", "covariance"):
        assert np.array_equal(getattr(back, f), getattr(cal, f))
    assert back.parameter_names == cal.parameter_names
    assert back.datum == json.loads(json.dumps(cal.datum))


@pytest.mark.parametrize("n", [4, 6, 8])
def test_ground_truth_networks(n):
    """Networks of 4, 6, 8 stations are recovered within their stated uncertainty."""
    chi2 = []
    for seed in range(6):
        if n == 4:
            S, H = paper_layout()
        else:
            S = ring_layout(n)
            H = np.array([1500.0, 1500.0, 2000.0])
        rng, S, H, _T, L, _ = _session(1000 * n + seed, S, H, m=25)
        res = self_calibrate(L, SIGMA, nominal=perturb(S, 100, rng), home=perturb(H, 100, rng))
        assert res.converged and res.global_test.passed in (True, False)
        chi2.append(_normalised_chi2(res, truth_params(S, H)))
        assert res.redundancy.shape == (25, n)
    p = 3 * n - 3
    assert stats.chi2.ppf(0.0005, 6 * p) < sum(chi2) < stats.chi2.ppf(0.9995, 6 * p)


def test_absolute_distances_and_free_datum():
    S, H = ring_layout(6), np.array([1500.0, 1500.0, 2000.0])
    rng, S, H, _T, L, A = _session(31, S, H, m=15, absolute_sigma=0.005)
    nom = perturb(S, 100, rng)
    res = self_calibrate(L, SIGMA, absolute=A, absolute_sigma=0.005, nominal=nom,
                         home=perturb(H, 100, rng), options=SelfCalOptions(datum="free"))
    assert res.converged
    assert res.datum["type"] == "free"
    assert len(res.parameter_names) == 3 * 6 + 3
    assert res.absolute_residuals is not None
    # inner constraints: covariance has the 6-dimensional datum defect
    ev = np.linalg.eigvalsh(res.covariance)
    assert np.sum(ev < 1e-12 * ev.max()) == 6
    # the stations' shape is the truth's (distances between stations are datum-free)
    dS = np.linalg.norm(res.stations[:, None] - res.stations[None], axis=-1)
    dT = np.linalg.norm(S[:, None] - S[None], axis=-1)
    assert np.max(np.abs(dS - dT)) < 0.05
    # the frame is the nominal's (least-squares fit): residual offsets ~ start errors
    assert np.max(np.abs(res.stations - S)) < 150
    # the same data in the 321 datum give identical residuals
    res321 = self_calibrate(L, SIGMA, absolute=A, absolute_sigma=0.005, nominal=nom,
                            home=perturb(H, 100, rng))
    assert np.allclose(res321.residuals, res.residuals, atol=1e-8)
    assert res321.variance_factor == pytest.approx(res.variance_factor, rel=1e-6)


def test_gross_errors_four_stations_name_targets():
    rng, S, H, _T, L, _ = _session(2)
    bad = {(3, 1): 0.5, (7, 2): -0.5, (12, 0): 0.5}
    for (j, i), e in bad.items():
        L[j, i] += e
    res = self_calibrate(L, SIGMA, nominal=perturb(S, 200, rng), home=perturb(H, 200, rng),
                         options=SelfCalOptions(reject_outliers=True))
    assert {r["target"] for r in res.rejected} == {3, 7, 12}
    assert all(r["station"] is None for r in res.rejected)
    assert res.global_test.passed
    assert np.isnan(res.targets[[3, 7, 12]]).all()
    assert _normalised_chi2(res, truth_params(S, H)) < stats.chi2.ppf(0.999, 9)


def test_gross_errors_six_stations_name_observations():
    S, H = ring_layout(6), np.array([1500.0, 1500.0, 2000.0])
    rng, S, H, _T, L, _ = _session(5, S, H, m=30)
    bad = {(4, 1): 0.5, (11, 5): -0.5, (20, 3): 0.5}
    for (j, i), e in bad.items():
        L[j, i] += e
    res = self_calibrate(L, SIGMA, nominal=perturb(S, 100, rng), home=perturb(H, 100, rng),
                         options=SelfCalOptions(reject_outliers=True))
    assert {(r["target"], r["station"]) for r in res.rejected} == set(bad)
    for r in res.rejected:
        assert abs(r["w"]) > res.critical_value
        assert r["value"] == pytest.approx(L[r["target"], r["station"]])
    assert res.global_test.passed
    assert np.isnan(res.residuals[4, 1])
    assert not res.snooping.any()


def test_huber_downweights_gross_errors_with_six_stations():
    S, H = ring_layout(6), np.array([1500.0, 1500.0, 2000.0])
    rng, S, H, _T, L, _ = _session(6, S, H, m=30)
    L[4, 1] += 0.5
    L[20, 3] -= 0.5
    plain = self_calibrate(L, SIGMA, nominal=perturb(S, 100, rng), home=H)
    hub = self_calibrate(L, SIGMA, nominal=perturb(S, 100, rng), home=H,
                         options=SelfCalOptions(robust="huber"))
    truth = truth_params(S, H)
    assert hub.weights_factor[4, 1] < 0.05 and hub.weights_factor[20, 3] < 0.05
    err_plain = np.abs(plain.parameters - truth).max()
    err_hub = np.abs(hub.parameters - truth).max()
    assert err_hub < 0.5 * err_plain


def test_wrong_local_minimum_detected_and_retried():
    """B4 mirrored through the B1-B2-B3 plane in the start (z4 > 0): the LM from there
    often lands in a wrong minimum; it must be detected and the restarts must recover."""
    S, H = paper_layout()
    truth = truth_params(S, H)
    retried = 0
    for seed in range(8):
        rng, S, H, _T, L, _ = _session(seed)
        nom = perturb(S, 200, rng)
        nom[3, 2] *= -1
        res = self_calibrate(L, SIGMA, nominal=nom, home=perturb(H, 200, rng),
                             options=SelfCalOptions(out_of_plane_sign=-1))
        assert res.converged and res.global_test.passed, res.message
        assert _normalised_chi2(res, truth) < stats.chi2.ppf(0.9999, 9)
        if not res.attempts[0]["accepted"]:
            retried += 1
            assert len(res.attempts) > 1
            assert any(a["accepted"] for a in res.attempts[1:])
    assert retried >= 1


def test_mirror_image_is_reflected_to_the_requested_handedness():
    _rng, S, H, _T, L, _ = _session(9)
    mirrored = S * np.array([1, 1, -1.0])
    res = self_calibrate(L, SIGMA, nominal=mirrored, home=H * np.array([1, 1, -1.0]))
    assert res.stations[3, 2] > 0  # follows the nominal's handedness
    res2 = self_calibrate(L, SIGMA, nominal=mirrored, home=H * np.array([1, 1, -1.0]),
                          options=SelfCalOptions(out_of_plane_sign=-1))
    assert res2.stations[3, 2] < 0
    assert np.allclose(res2.stations, to_321(S, S), atol=0.2)
    assert np.allclose(res.parameters * np.where(np.char.startswith(
        np.array(res.parameter_names), "z"), -1, 1), res2.parameters, atol=1e-6)


def test_no_nominal_multistart():
    _rng, S, H, _T, L, _ = _session(2)
    res = self_calibrate(L, SIGMA, options=SelfCalOptions(seed=0))
    assert res.converged and res.global_test.passed
    assert _normalised_chi2(res, truth_params(S, H)) < stats.chi2.ppf(0.9999, 9)


def test_coplanar_layout_raises():
    S, H = paper_layout(z4=0.0)
    _rng, S, H, _T, L, _ = _session(3, S, H)
    with pytest.raises(GeometryError, match="coplanar") as exc:
        self_calibrate(L, SIGMA, nominal=S, home=H)
    assert exc.value.reason == "coplanar_stations"
    assert "out-of-plane spread" in exc.value.message


def test_coplanar_truth_from_perturbed_starts_is_degenerate_geometry():
    """True stations coplanar (z4 = 0), start values not (nominal +- 200 mm): the solve
    cannot converge, and the session is reported as degenerate geometry with the figures,
    not as a convergence failure."""
    S, H = paper_layout(z4=0.0)
    for seed in (3, 4):
        rng, S, H, _T, L, _ = _session(seed, S, H)
        nom, h0 = perturb(S, 200, rng), perturb(H, 200, rng)
        with pytest.raises(GeometryError) as exc:
            self_calibrate(L, SIGMA, nominal=nom, home=h0, options=SelfCalOptions(seed=0))
        err = exc.value
        assert err.reason == "coplanar_stations", err.message
        assert "estimated stations are nearly coplanar" in err.message
        m = re.search(r"out-of-plane spread ([0-9.e+-]+) mm over ([0-9.e+-]+) mm; "
                      r"condition number of the reduced normal matrix ([0-9.e+-]+|inf)",
                      err.message)
        assert m, err.message
        spread, extent = float(m.group(1)), float(m.group(2))
        assert spread < 0.01 * extent and 1000 < extent < 5000
        assert float(m.group(3)) > 1e10
        assert "did not converge" in err.message


def test_under_determined_session_raises():
    _rng, S, H, _T, L, _ = _session(4, m=6)
    with pytest.raises(DataError, match=r"4 stations need at least 9 targets.*got 6"):
        self_calibrate(L, SIGMA, nominal=S, home=H)
    _rng, S, H, _T, L, _ = _session(4, m=9)
    L[0, 0] = np.nan  # 35 readings for 36 unknowns
    with pytest.raises(DataError, match="1 readings missing"):
        self_calibrate(L, SIGMA, nominal=S, home=H)


def test_bad_inputs_raise():
    _rng, S, _H, _T, L, _ = _session(4)
    with pytest.raises(GeometryError, match="at least 4 stations"):
        self_calibrate(L[:, :3], SIGMA)
    with pytest.raises(DataError, match="positive"):
        self_calibrate(L, 0.0, nominal=S)
    with pytest.raises(DataError, match="shape"):
        self_calibrate(L, SIGMA, nominal=S[:3])
    L2 = L.copy()
    L2[5, :2] = np.nan
    with pytest.raises(DataError, match="fewer than 3 readings"):
        self_calibrate(L2, SIGMA, nominal=S)
    with pytest.raises(DataError, match="2-D"):
        self_calibrate(L[0], SIGMA)


def test_nearly_coplanar_is_ill_conditioned_not_garbage():
    S, H = paper_layout(z4=-0.5)
    _rng, S, H, _T, L, _ = _session(12, S, H)
    with pytest.raises(GeometryError, match="singular"):
        self_calibrate(L, SIGMA, nominal=S, home=H)
    S, H = paper_layout(z4=-5.0)
    _rng, S, H, _T, L, _ = _session(12, S, H)
    res = self_calibrate(L, SIGMA, nominal=S, home=H)
    # solvable, but with a large uncertainty: honest, not silently precise
    assert res.parameter_sigmas.max() > 0.5


@pytest.mark.parametrize("seed", [31, 121])
def test_home_point_estimated_when_the_centroid_start_is_a_wrong_minimum(seed):
    """No home point given: in these sessions the home start from the station centroid
    ends in a wrong minimum (robust s0 in the thousands). The other home candidates are
    tried with the lean solver before the batched routes, and the result is the solution
    the calibration has with the home point given."""
    rng, S, H, _T, L, _ = _session(seed)
    nom = perturb(S, 200, rng)
    res = self_calibrate(L, SIGMA, nominal=nom)
    assert res.converged and res.global_test.passed, res.message
    first, last = res.attempts[0], res.attempts[-1]
    assert not first["accepted"] and first["robust_s0"] > 100
    assert last["accepted"] and "candidate" in last["start"]
    assert len(res.attempts) <= 7  # no batched multistart was needed
    given = self_calibrate(L, SIGMA, nominal=nom, home=H)
    assert np.abs(res.parameters - given.parameters).max() < 1e-5
    assert _normalised_chi2(res, truth_params(S, H)) < stats.chi2.ppf(0.9999, 9)
