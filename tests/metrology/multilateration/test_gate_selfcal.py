"""The gate between a self-calibration and production (issue 10, numerical core).

Every session here is simulated *independently of the solver*: the lengths come straight
from the paper's equation l_ij = |P_j - B_i| - |P_0 - B_i| + noise (numpy only, no helper of
metrology.multilateration), the truth is expressed in its 321 frame by the test's own
frame construction, and layouts, targets and start values are drawn at random over
realistic ranges. Rates are counted over many sessions; what a result "passes as good"
means here: returned (no exception) without a flag of severity "fail".

Figures (N sessions each, measured when written; see the test docstrings):
``.venv/bin/python -m pytest -q tests/metrology/multilateration/test_gate_selfcal.py -s``
prints them.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from metrology.errors import ConvergenceError
from metrology.multilateration import SelfCalOptions, self_calibrate
from metrology.multilateration._handedness import (
    nominal_z_and_covariance,
    out_of_plane_coordinates,
    out_of_plane_jacobian,
)

SIGMA = 0.001  # mm


# ----------------------------------------------------------------- independent simulator
def lengths(B: np.ndarray, P0: np.ndarray, T: np.ndarray, sigma: float,
            rng: np.random.Generator) -> np.ndarray:
    """l_ij = |P_j - B_i| - |P_0 - B_i| + e_ij, e ~ N(0, sigma^2); (m, n)."""
    d = np.sqrt(((T[:, None, :] - B[None, :, :]) ** 2).sum(-1))
    d0 = np.sqrt(((P0[None, :] - B) ** 2).sum(-1))
    return d - d0[None, :] + sigma * rng.standard_normal(d.shape)


def frame321(B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows x, y, z of the 321 frame (B1 origin, B2 on +x, B3 in the xy plane, y3 > 0,
    z = x cross y) and its origin."""
    x = (B[1] - B[0]) / np.linalg.norm(B[1] - B[0])
    v = B[2] - B[0]
    y = v - (v @ x) * x
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)]), B[0]


def in321(B: np.ndarray, X: np.ndarray) -> np.ndarray:
    R, o = frame321(B)
    return (X - o) @ R.T


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    Q, Rr = np.linalg.qr(rng.standard_normal((3, 3)))
    Q = Q * np.sign(np.diag(Rr))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return Q


def paper_stations(z4: float) -> tuple[np.ndarray, np.ndarray]:
    """The paper's Table 1 layout with B4 at height z4, home point at the optimal point."""
    s3 = np.sqrt(3.0)
    B = np.array([[0.0, 0.0, 0.0], [3000.0, 0.0, 0.0], [1500.0, 1500.0 * s3, 0.0],
                  [1500.0, 1500.0 / s3, z4]])
    return B, np.array([1500.0, 1500.0 / s3, 1500.0 / np.sqrt(6.0)])


def box_targets(m: int, rng: np.random.Generator) -> np.ndarray:
    """The paper's target volume [0, 3000] x [0, 3000] x [500, 3500] mm."""
    return np.array([0.0, 0.0, 500.0]) + np.array([3000.0, 3000.0, 3000.0]) * rng.random((m, 3))


def near_planar_session(rng: np.random.Generator, m: int = 20):
    """A realistic near-planar layout in an arbitrary frame: B1..B3 a triangle of about
    3 m sides (each corner +-300 mm), B4 inside it 50-200 mm off their plane (either
    side), targets and home point 0.5-3.5 m above the plane; then rotated and shifted at
    random. Returns (stations, home, targets, z4 of the truth in its 321 frame)."""
    tri = np.array([[0.0, 0.0], [3000.0, 0.0], [1500.0, 2600.0]])
    tri = tri + rng.uniform(-300, 300, tri.shape)
    z4 = rng.choice([-1.0, 1.0]) * rng.uniform(50, 200)
    c = tri.mean(axis=0) + rng.uniform(-400, 400, 2)
    B = np.array([[*tri[0], 0.0], [*tri[1], 0.0], [*tri[2], 0.0], [*c, z4]])
    T = np.column_stack([rng.uniform(0, 3000, m), rng.uniform(0, 2600, m),
                         rng.uniform(500, 3500, m)])
    H = np.array([rng.uniform(800, 2200), rng.uniform(600, 1800), rng.uniform(400, 1200)])
    Q = random_rotation(rng)
    t = rng.uniform(-5000, 5000, 3)
    B, T, H = B @ Q.T + t, T @ Q.T + t, H @ Q.T + t
    z4_321 = float(in321(B, B)[3, 2])
    assert np.sign(z4_321) == np.sign(z4)  # proper rotation: handedness kept
    return B, H, T, z4_321


def fails(res) -> bool:
    return any(f["severity"] == "fail" for f in res.flags)


def apriori_sigmas(res) -> np.ndarray:
    """The parameters' sigmas from the stated noise alone (sigma0 = 1): the yardstick of
    "off by k sigma" at low dof, where the s0-scaled sigma scatters (dof 8: s0^2 = 0.4 is
    not rare, and an error of 3 a-priori sigmas would read as 5)."""
    return np.sqrt(np.diag(res.covariance_apriori))


def truth_parameters(B: np.ndarray, H: np.ndarray) -> np.ndarray:
    """x2, x3, y3, x4, y4, z4, x0, y0, z0 of the truth (the 321 datum)."""
    S = in321(B, B)
    h = in321(B, H)
    return np.array([S[1, 0], S[2, 0], S[2, 1], *S[3], *h])


# ----------------------------------------------------------------- unit: the evidence
def test_out_of_plane_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    P = rng.uniform(-2000, 2000, (6, 3))
    G = out_of_plane_jacobian(P)
    h = 1e-4
    for i in range(6):
        for c in range(3):
            Pp, Pm = P.copy(), P.copy()
            Pp[i, c] += h
            Pm[i, c] -= h
            fd = (out_of_plane_coordinates(Pp) - out_of_plane_coordinates(Pm)) / (2 * h)
            assert np.allclose(G[:, i, c], fd, atol=1e-6), (i, c)
    # the z's are the 321 frame's (same sign convention as the solver's frame)
    assert np.allclose(out_of_plane_coordinates(P), in321(P, P)[3:, 2])
    # the solver's one-pass covariance of the z's is the Jacobian's G diag(s^2) G^T
    s = rng.uniform(10, 200, 6)
    Gf = (G * s[None, :, None]).reshape(3, -1)
    z, C = nominal_z_and_covariance(P, s)
    assert np.allclose(z, out_of_plane_coordinates(P))
    assert np.allclose(C, Gf @ Gf.T, rtol=1e-12, atol=1e-9)


# ----------------------------------------------------------------- the scenarios
def test_mirror_scenario_home_point_evidence_outweighs_the_out_of_plane_station():
    """Truth z4 = -50, nominal B4 at z = +30, home start at the true z0 = +612: the home
    point's evidence (612 mm against 100 mm) outweighs B4's (30 mm), so the result has the
    true handedness (it came back mirrored, 'global test passed', before)."""
    rng = np.random.default_rng(1)
    B, H = paper_stations(-50.0)
    L = lengths(B, H, box_targets(20, rng), SIGMA, rng)
    nom = B.copy()
    nom[3, 2] = 30.0
    res = self_calibrate(L, SIGMA, nominal=nom, home=H)
    assert res.stations[3, 2] == pytest.approx(-50.0, abs=0.5)
    assert res.home[2] == pytest.approx(H[2], abs=0.5)
    hd = res.handedness
    assert hd["decided"] and hd["source"] == "nominal" and hd["evidence"] > 3
    by = {c["source"]: c["evidence"] for c in hd["contributions"]}
    assert by["home point"] > 3 and by["home point"] > abs(by["station 4"])
    assert not fails(res)
    d = json.loads(json.dumps(res.to_dict()))
    assert d["handedness"]["decided"] is True and d["flags"] == []


def test_mirror_scenario_without_home_point_is_reported_undecided():
    """The same session without the home point: B4's 30 mm alone cannot decide
    (0.3 sigma); the result says so with a 'fail' flag instead of guessing."""
    rng = np.random.default_rng(1)
    B, H = paper_stations(-50.0)
    L = lengths(B, H, box_targets(20, rng), SIGMA, rng)
    nom = B.copy()
    nom[3, 2] = 30.0
    res = self_calibrate(L, SIGMA, nominal=nom)
    assert not res.handedness["decided"]
    assert abs(res.handedness["evidence"]) < 3
    codes = {f["code"]: f["severity"] for f in res.flags}
    assert codes.get("handedness_undecided") == "fail"
    assert "handedness_undecided" in res.message
    # the explicit option still decides
    res2 = self_calibrate(L, SIGMA, nominal=nom, options=SelfCalOptions(out_of_plane_sign=-1))
    assert res2.handedness["decided"] and res2.handedness["source"] == "option"
    assert res2.stations[3, 2] < 0 and not fails(res2)


def test_singular_start_leads_to_other_starts():
    """Nominal B4 at z = -2 (truth -50): the normal matrix is singular at the start values;
    other starts are tried and the plausible solution is returned (it raised before)."""
    rng = np.random.default_rng(1)
    B, H = paper_stations(-50.0)
    L = lengths(B, H, box_targets(20, rng), SIGMA, rng)
    nom = B.copy()
    nom[3, 2] = -2.0
    res = self_calibrate(L, SIGMA, nominal=nom, home=H)
    assert "singular" in res.attempts[0].get("error", "")
    assert any(a["accepted"] for a in res.attempts[1:])
    err = np.abs(res.parameters - truth_parameters(B, H)) / res.parameter_sigmas
    assert err.max() < 5
    assert res.global_test.passed and not fails(res)


def test_reproducible_by_default_eight_identical_calls():
    """seed=None: the random restarts draw from a seed derived from the content, so eight
    identical calls of a near-planar session that needs restarts give the same bytes;
    other data give another seed."""
    for k in range(40):  # the first session whose nominal start is not plausible
        rng = np.random.default_rng(700 + k)
        B, H, T, _z4 = near_planar_session(rng)
        L = lengths(B, H, T, SIGMA, rng)
        nom = B + rng.uniform(-200, 200, B.shape)
        try:
            first = self_calibrate(L, SIGMA, nominal=nom)
        except ConvergenceError:
            continue
        if first.seed is not None:
            break
    else:
        pytest.fail("no near-planar session needed restarts")
    ref = json.dumps(first.to_dict(), sort_keys=True)
    for _ in range(7):
        again = self_calibrate(L, SIGMA, nominal=nom)
        assert again.seed == first.seed
        assert json.dumps(again.to_dict(), sort_keys=True) == ref
    L2 = L.copy()
    L2[0, 0] += 1e-6
    assert self_calibrate(L2, SIGMA, nominal=nom).seed != first.seed
    # an explicit seed is used as given
    assert self_calibrate(L, SIGMA, nominal=nom, options=SelfCalOptions(seed=5)).seed == 5


def test_no_plausible_solution_raises_with_its_reason():
    """Data that no start explains (the noise is 50 x the stated sigma): the job fails
    with reason no_plausible_solution naming the lengths, never a result."""
    rng = np.random.default_rng(4)
    B, H = paper_stations(-3000 / np.sqrt(6))
    L = lengths(B, H, box_targets(20, rng), 50 * SIGMA, rng)
    with pytest.raises(ConvergenceError) as exc:
        self_calibrate(L, SIGMA, nominal=B + rng.uniform(-200, 200, B.shape), home=H,
                       options=SelfCalOptions(restart_rounds=2))
    assert exc.value.reason == "no_plausible_solution"
    assert exc.value.field == "lengths"
    assert "robust s0" in exc.value.message


# ----------------------------------------------------------------- rates over sessions
def test_near_planar_layouts_mirrored_results_never_pass():
    """200 near-planar sessions (|z4| 50-200 mm, either side; nominal stations +-200 mm
    off the truth, home point given +-200 mm in half of them): a mirrored result returned
    without a 'fail' flag: 0 %. Measured: 0 / 200 mirrored-and-passing; the rest are
    correct (decided; 98 / 200) or flagged fail (102 / 200: handedness_undecided - without
    the home point |z4| <= 200 mm alone is below 3 sigma of a 100 mm nominal); none raised
    no_plausible_solution."""
    mirrored_pass = decided_ok = flagged = raised = 0
    N = 200
    for s in range(N):
        rng = np.random.default_rng(10_000 + s)
        B, H, T, z4 = near_planar_session(rng)
        L = lengths(B, H, T, SIGMA, rng)
        nom = B + rng.uniform(-200, 200, B.shape)
        home = H + rng.uniform(-200, 200, 3) if s % 2 == 0 else None
        try:
            res = self_calibrate(L, SIGMA, nominal=nom, home=home)
        except ConvergenceError as exc:
            assert exc.reason == "no_plausible_solution", exc.message
            raised += 1
            continue
        mirrored = np.sign(res.stations[3, 2]) != np.sign(z4)
        if fails(res):
            flagged += 1
        elif mirrored:
            mirrored_pass += 1
        else:
            decided_ok += 1
            assert abs(res.stations[3, 2] - z4) < 1.0
    print(f"\nnear-planar, {N} sessions: mirrored & passing {mirrored_pass}, correct & passing "
          f"{decided_ok}, flagged fail {flagged}, no_plausible_solution {raised}")
    assert mirrored_pass == 0
    assert decided_ok >= 0.4 * N  # the home point decides: not everything is flagged
    assert raised <= 0.05 * N


def test_wrong_minima_never_returned_as_success():
    """Truth z4 = +200 / +500 (B4 on the targets' side, where wrong minima are common),
    nominal +-200 mm off, home point +-200 mm or estimated: 200 sessions. A result returned
    without a 'fail' flag whose stations are off by more than 10 of its own sigmas: 0 %
    (they came back as the lowest-cost wrong minimum, station errors 200-770 mm, before).
    Measured: 0 / 200; 168 / 200 reach the truth and pass, the others are flagged fail
    (handedness_undecided: z4 = +200 without the home point), none raised."""
    wrong = ok = raised = 0
    N = 200
    for s in range(N):
        rng = np.random.default_rng(20_000 + s)
        B, H = paper_stations(200.0 if s % 2 == 0 else 500.0)
        L = lengths(B, H, box_targets(20, rng), SIGMA, rng)
        nom = B + rng.uniform(-200, 200, B.shape)
        home = H + rng.uniform(-200, 200, 3) if s % 3 != 2 else None
        try:
            res = self_calibrate(L, SIGMA, nominal=nom, home=home)
        except ConvergenceError as exc:
            assert exc.reason == "no_plausible_solution", exc.message
            raised += 1
            continue
        if fails(res):
            continue
        err = np.abs(res.parameters - truth_parameters(B, H)) / res.parameter_sigmas
        if err.max() > 10:
            wrong += 1
        else:
            ok += 1
    print(f"\nz4 > 0, {N} sessions: wrong & passing {wrong}, correct {ok}, "
          f"no_plausible_solution {raised}")
    assert wrong == 0
    assert ok >= 0.8 * N


def _blunder_session(s: int, n_blunders: int | None):
    rng = np.random.default_rng(30_000 + s)
    B, H = paper_stations(-3000 / np.sqrt(6))
    L = lengths(B, H, box_targets(20, rng), SIGMA, rng)
    nb = int(rng.integers(1, 4)) if n_blunders is None else n_blunders
    bad = rng.choice(20, nb, replace=False)
    for j in bad:
        L[j, rng.integers(4)] += rng.choice([-0.5, 0.5])
    nom = B + rng.uniform(-200, 200, B.shape)
    home = H + rng.uniform(-200, 200, 3)
    return B, H, L, nom, home, set(int(j) for j in bad)


def test_four_stations_gross_errors_never_pass_with_a_wrong_solution():
    """4 stations, 1-3 gross errors of 0.5 mm (500 sigma), reject_outliers: 200 sessions.
    A final station / home error above 5 sigma (a-priori: the stated noise's; see
    apriori_sigmas) with the global test passed and no 'fail' flag: 0 % (7 % before,
    3.5 % passing). Measured: 0 / 200; exactly the erroneous targets removed in 198 / 200
    (2 innocent targets removed besides, none missed)."""
    bad_pass = exact = 0
    innocent = 0
    N = 200
    for s in range(N):
        B, H, L, nom, home, bad = _blunder_session(s, None)
        res = self_calibrate(L, SIGMA, nominal=nom, home=home,
                             options=SelfCalOptions(reject_outliers=True))
        err = np.abs(res.parameters - truth_parameters(B, H)) / apriori_sigmas(res)
        if err.max() > 5 and res.global_test.passed and not fails(res):
            bad_pass += 1
            print("\nwrong & passing:", s, sorted(bad), res.rejected, res.message)
        removed = {e["target"] for e in res.rejected}
        exact += removed == bad
        innocent += len(removed - bad)
    print(f"\n4 stations with gross errors, {N} sessions: wrong & passing {bad_pass}, exact "
          f"removals {exact}, innocent targets removed {innocent}")
    assert bad_pass == 0
    assert exact >= 0.95 * N


def test_snooping_false_alarm_rate_on_clean_data():
    """200 clean 4 x 20 sessions at alpha = 0.01: every target is one group test (local
    redundancy 1), so alpha x 4000 tests = 40 removals are expected. The count must be
    within [alpha / 2, 2 alpha] x tests, widened by 3 x its binomial scatter.
    Measured: 27 removals (rate 0.0068 per test)."""
    alpha = 0.01
    N, m = 200, 20
    removed = 0
    for s in range(N):
        rng = np.random.default_rng(40_000 + s)
        B, H = paper_stations(-3000 / np.sqrt(6))
        L = lengths(B, H, box_targets(m, rng), SIGMA, rng)
        res = self_calibrate(L, SIGMA, nominal=B + rng.uniform(-200, 200, B.shape),
                             home=H + rng.uniform(-200, 200, 3),
                             options=SelfCalOptions(reject_outliers=True, alpha=alpha))
        removed += len(res.rejected)
    expected = alpha * N * m
    scatter = np.sqrt(expected * (1 - alpha))
    print(f"\nclean sessions: {removed} removals, expected {expected:.0f} (alpha x tests)")
    assert 0.5 * expected - 3 * scatter <= removed <= 2 * expected + 3 * scatter


def test_swamping_session_removes_exactly_the_erroneous_targets():
    """A session where removing the largest test first takes innocent targets (the three
    gross errors drag the stations so that other targets' tests are the largest): the
    joint test of target sets finds the erroneous three, the global test passes at
    dof 8, and the result carries the many_rejections warning (3 of 11 dof)."""
    for s in range(200):
        B, H, L, nom, home, bad = _blunder_session(s, 3)
        res = self_calibrate(L, SIGMA, nominal=nom, home=home,
                             options=SelfCalOptions(reject_outliers=True))
        joint = [e for e in res.rejected if "joint" in e]
        if joint and len(joint[0]["joint"]["targets"]) == 3:
            break
    else:
        pytest.fail("no session needed a joint removal of three targets")
    assert {e["target"] for e in res.rejected} == bad
    assert res.global_test.passed and res.dof == 8
    codes = {f["code"]: f["severity"] for f in res.flags}
    assert codes == {"many_rejections": "warn"}
    err = np.abs(res.parameters - truth_parameters(B, H)) / res.parameter_sigmas
    assert err.max() < 5
    assert res.snooping_summary["stop"] == "no_gross_error"


def test_snooping_stopped_at_a_limit_is_a_fail_flag():
    """Three gross errors, at most one removal allowed: snooping stops with a test still
    above its critical value and says so (snooping_limit_reached, severity fail)."""
    _B, _H, L, nom, home, _bad = _blunder_session(3, 3)
    res = self_calibrate(L, SIGMA, nominal=nom, home=home,
                         options=SelfCalOptions(reject_outliers=True, max_rejections=1))
    codes = {f["code"]: f["severity"] for f in res.flags}
    assert codes.get("snooping_limit_reached") == "fail"
    summary = res.snooping_summary
    assert summary["limit_reached"] and summary["stop"] in ("max_rejections", "redundancy")
    assert summary["statistic"] > res.critical_value
    assert len(res.rejected) <= 1
