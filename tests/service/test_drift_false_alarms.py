"""The drift test of two versions says "drift" as often as its alpha says, no more.

Pairs of self-calibrations of one unchanged network (each pair its own random layout, 20
random targets per session, bad nominal start values), simulated from the paper's
equations (tests/support/sessions.py, no code shared with the solver), go through the
service; each pair's diff is tested. The versions' covariances are s0^2-scaled with 11 dof,
so a chi-square test flags about 2-3 times alpha (12.0 % of these 200 pairs at alpha = 5 %,
14.7 % of another 300); the F test at the Welch-Satterthwaite dof must stay within the
binomial spread of alpha (6.7 % of those 300).
"""

from __future__ import annotations

import numpy as np

from service.usecases.jobs import execute_job
from tests.support.sessions import (
    NOMINAL_STATIONS,
    relative_lengths,
    selfcal_truth,
    selfcal_upload,
)

PAIRS = 200
ALPHA = 0.05


def _layout(rng: np.random.Generator) -> np.ndarray:
    """The paper's tetrahedron moved by up to ~100 mm in the coordinates the 3-2-1 datum
    leaves free (B1 origin, B2 on x, B3 in the xy plane)."""
    s = NOMINAL_STATIONS.copy()
    s[1, 0] += rng.normal(0, 50)
    s[2, :2] += rng.normal(0, 50, 2)
    s[3] += rng.normal(0, 50, 3)
    return s


def test_unchanged_networks_are_flagged_at_the_stated_rate(client, network):
    rng = np.random.default_rng(20261215)
    numbers = []
    for _ in range(PAIRS):
        truth = _layout(rng)
        nominal = truth.copy()
        nominal[1, 0] += rng.normal(0, 10)
        nominal[2, :2] += rng.normal(0, 10, 2)
        nominal[3] += rng.normal(0, 10, 3)
        pair = []
        for _session in range(2):
            stations, home, targets = selfcal_truth(rng, stations=truth)
            lengths = relative_lengths(stations, home, targets, 0.001, rng)
            r = client.post("/v1/sessions", json=selfcal_upload(network, lengths, 0.001,
                                                                 nominal=nominal))
            assert r.status_code == 202, r.text
            job = r.json()["job"]["id"]
            assert execute_job(job, "test-worker") == "succeeded"
            pair.append(client.get(f"/v1/jobs/{job}").json()["created_version"]["number"])
        numbers.append(pair)
    global_p, flagged, param_flags, n_params = [], 0, 0, 0
    for a, b in numbers:
        d = client.get(f"/v1/networks/{network}/versions/diff?from={a}&to={b}"
                       f"&alpha={ALPHA}").json()
        global_p.append(d["global_test"]["p_value"])
        assert d["global_test"]["dof_variance"] is not None  # s0^2-scaled: finite dof
        flagged += d["drift_detected"]
        tested = [p for p in d["parameters"] if not p["fixed"] and p["station"] != "home"]
        param_flags += any(p["significant"] for p in tested)
        n_params += 1
    p = np.array(global_p)
    spread = 3 * np.sqrt(ALPHA * (1 - ALPHA) / PAIRS)  # 3 binomial sigma: 0.046
    rate = float(np.mean(p < ALPHA))
    assert 0.01 <= rate <= ALPHA + spread, f"global test flags {rate:.1%} at alpha {ALPHA}"
    assert float(np.mean(p < 0.01)) <= 0.01 + 3 * np.sqrt(0.01 * 0.99 / PAIRS)
    assert float(np.mean(p < 0.5)) >= 0.5 - 3 * np.sqrt(0.25 / PAIRS)  # not over-cautious
    # family-wise (Bonferroni over stations, and over parameters): at most alpha
    assert flagged / PAIRS <= ALPHA + spread, f"stations flagged in {flagged} pairs"
    assert param_flags / n_params <= ALPHA + spread, f"parameters flagged in {param_flags}"
