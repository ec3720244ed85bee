"""Batched positioning: closed form, statuses, outliers, honest uncertainties."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from metrology.errors import DataError
from metrology.wmps import ReferenceField, forward, position
from metrology.wmps.simulate import RegionalSigma, igps_planes, make_transmitter, simulate_scans

from .conftest import workspace_points


@pytest.mark.parametrize("method", ["linear", "angle", "angle-fixed"])
def test_closed_form_machine_precision(ring4, method) -> None:
    rng = np.random.default_rng(1)
    X = workspace_points(rng, 500)
    res = position(ring4, forward(ring4, X), method=method, sigma=1e-5)
    assert np.all(res.status == "ok")
    assert np.max(np.abs(res.positions - X)) < 1e-9
    assert np.nanmax(np.abs(res.residuals)) < 1e-12
    assert not res.outlier.any()


def test_dynamic_closed_form(pair) -> None:
    rng = np.random.default_rng(2)
    X = rng.uniform([500, 2000, 500], [3500, 4500, 2000], (50, 3))
    refs = ReferenceField(X[:3], np.full((3, 2, 2), 2e-5), np.full((3, 2, 2), 30))
    res = position(pair, forward(pair, X), method="angle-dynamic", references=refs)
    assert np.all(res.ok) and np.max(np.abs(res.positions - X)) < 1e-9
    np.testing.assert_allclose(res.weights, 1.0 / 2e-5**2)


def test_too_few_planes_and_failures_are_per_point(ring4) -> None:
    rng = np.random.default_rng(3)
    X = workspace_points(rng, 6)
    th = forward(ring4, X)
    th[0, 1:] = np.nan  # one transmitter only
    th[1, 2:] = np.nan
    th[1, 1, 1] = np.nan  # 3 planes from 2 transmitters
    th[2, 0, 0] = np.nan  # 7 planes: fine
    res = position(ring4, th, method="angle", sigma=1e-5)
    assert res.status.tolist()[:3] == ["too_few_planes", "too_few_planes", "ok"]
    assert np.all(np.isnan(res.positions[:2])) and np.all(np.isnan(res.covariance[:2]))
    assert np.all(res.ok[2:]) and res.n_planes[2] == 7
    np.testing.assert_allclose(res.positions[2:], X[2:], atol=1e-9)
    d = res.to_dict()
    json.dumps(d, allow_nan=False)
    assert d["positions"][0] == [None, None, None]
    assert d["summary"]["status_counts"]["too_few_planes"] == 2


def test_parallel_planes_flagged() -> None:
    """Fans through the head centre (d = 0): a receiver on the line through both heads sees
    four planes that all contain that line -> rank 2 -> 'parallel_planes', never a point."""
    P = igps_planes(offsets=(0.0, 0.0))
    trs = [make_transmitter([0, 0, 1000.0], 0.2, planes=P),
           make_transmitter([4000, 1000, 1500.0], 1.9, planes=P)]
    X = np.array([[2000.0, 500.0, 1250.0], [1500.0, 3000.0, 1000.0]])
    res = position(trs, forward(trs, X), method="angle", sigma=1e-5)
    assert res.status.tolist() == ["parallel_planes", "ok"]
    assert np.all(np.isnan(res.positions[0]))
    # near the line: finite but badly conditioned -> also flagged with a strict threshold
    Xn = np.array([[2000.0, 500.0, 1252.0]])
    r2 = position(trs, forward(trs, Xn), method="angle", sigma=1e-5, max_condition=50.0)
    assert r2.status[0] == "parallel_planes"


def test_no_convergence_is_reported(ring4) -> None:
    rng = np.random.default_rng(4)
    X = workspace_points(rng, 20)
    th = simulate_scans(ring4, X, 2e-5, rng)
    res = position(ring4, th, method="angle", sigma=2e-5, max_iter=1)
    assert np.all(res.status == "no_convergence")
    assert np.all(np.isnan(res.positions))


def test_single_bad_plane_flagged_and_removed(ring4) -> None:
    rng = np.random.default_rng(5)
    X = workspace_points(rng, 200)
    sig = 1e-5
    th = simulate_scans(ring4, X, sig, rng)
    bad_t, bad_j = rng.integers(0, 4, 200), rng.integers(0, 2, 200)
    th[np.arange(200), bad_t, bad_j] += 30 * sig  # a single gross error per point
    res = position(ring4, th, method="angle-fixed", sigma=sig)
    assert res.outlier.mean() > 0.95
    worst = np.nanargmax(np.abs(res.standardised).reshape(200, -1), axis=1)
    assert np.mean(worst == 2 * bad_t + bad_j) > 0.9  # identified
    res2 = position(ring4, th, method="angle-fixed", sigma=sig, remove_outliers=True)
    hit = res2.rejected[np.arange(200), bad_t, bad_j]
    assert hit.mean() > 0.9 and res2.rejected.sum(axis=(1, 2)).max() == 1
    assert np.all(res2.n_planes[hit] == 7)
    e = np.linalg.norm(res2.positions[hit] - X[hit], axis=1)
    assert np.median(e) < 0.2 * np.median(np.linalg.norm(res.positions - X, axis=1))
    assert res2.outlier.mean() < 0.1
    # clean points are not flagged (alpha = 0.001 per plane, 8 planes)
    clean = position(ring4, simulate_scans(ring4, X, sig, rng), method="angle-fixed",
                     sigma=sig)
    assert clean.outlier.mean() < 0.03


def test_two_transmitters_bad_plane_detected_not_removed(pair) -> None:
    rng = np.random.default_rng(6)
    X = rng.uniform([500, 2000, 500], [3500, 4500, 2000], (100, 3))
    sig = 1e-5
    th = simulate_scans(pair, X, sig, rng)
    th[:, 1, 0] += 40 * sig
    res = position(pair, th, method="angle-fixed", sigma=sig, remove_outliers=True)
    assert res.outlier.mean() > 0.8  # detected ...
    assert not res.rejected.any()  # ... but with 4 planes (1 redundancy) not identifiable
    w = np.abs(res.standardised[res.ok])
    np.testing.assert_allclose(w, w[:, :1, :1] * np.ones_like(w), rtol=1e-3)


def _coverage(res, X) -> tuple[float, np.ndarray]:
    ok = res.ok
    e = res.positions[ok] - X[ok]
    C = res.covariance[ok]
    md = np.einsum("ki,kij,kj->k", e, np.linalg.inv(C), e)
    cov3 = float(np.mean(md <= stats.chi2.ppf(0.95, 3)))
    z = e / np.sqrt(np.einsum("kii->ki", C))
    return cov3, np.mean(np.abs(z) <= stats.norm.ppf(0.975), axis=0)


def test_honest_uncertainty_known_sigma_map(ring4) -> None:
    """20,000 points, plane- and region-dependent noise: 95 % regions cover 94-96 %."""
    rng = np.random.default_rng(7)
    X = workspace_points(rng, 20000)
    centres = workspace_points(rng, 6)
    smap = RegionalSigma(centres, rng.uniform(5e-6, 4e-5, (6, 4, 2)))
    th = simulate_scans(ring4, X, smap, rng)
    for method in ("angle-fixed", "angle", "linear"):
        res = position(ring4, th, method=method, sigma=smap(X))
        assert res.ok.mean() > 0.999
        c3, cax = _coverage(res, X)
        print(f"{method}: 3D chi2 coverage {c3:.4f}, per-axis {np.round(cax, 4)}")
        assert 0.94 <= c3 <= 0.96, method
        assert np.all((cax >= 0.94) & (cax <= 0.96)), method
    # weighted beats unweighted when the noise differs by plane
    e = {m: np.linalg.norm(position(ring4, th, method=m, sigma=smap(X)).positions - X, axis=1)
         for m in ("angle-fixed", "angle")}
    assert np.mean(e["angle-fixed"]) < 0.9 * np.mean(e["angle"])


def test_honest_uncertainty_dynamic_weights(ring4) -> None:
    """Dynamic weights from the session's own reference scans (400 scans each)."""
    rng = np.random.default_rng(8)
    centres = workspace_points(rng, 5)
    smap = RegionalSigma(centres, rng.uniform(5e-6, 4e-5, (5, 4, 2)))
    refs = ReferenceField.from_scans(simulate_scans(ring4, centres, smap, rng, n_scans=400),
                                     transmitters=ring4)
    np.testing.assert_allclose(refs.positions, centres, atol=0.05)
    X = workspace_points(rng, 20000)
    th = simulate_scans(ring4, X, smap, rng)
    res = position(ring4, th, method="angle-dynamic", references=refs)
    c3, cax = _coverage(res, X)
    print(f"angle-dynamic: 3D chi2 coverage {c3:.4f}, per-axis {np.round(cax, 4)}")
    assert 0.94 <= c3 <= 0.96
    assert np.all((cax >= 0.94) & (cax <= 0.96))
    np.testing.assert_allclose(res.sigma, refs.sigma_at(X)[0], rtol=0.2)


def test_pooled_sigma_without_noise_model(ring4) -> None:
    rng = np.random.default_rng(9)
    X = workspace_points(rng, 3000)
    th = simulate_scans(ring4, X, 2e-5, rng)
    res = position(ring4, th, method="angle")
    assert res.sigma[0, 0, 0] == pytest.approx(2e-5, rel=0.05)
    assert any("pooled" in n for n in res.notes)


def test_geometry_figure_predicts_error(ring4) -> None:
    """geometry = position sd per unit noise along the plane normals at the receiver."""
    rng = np.random.default_rng(10)
    X = workspace_points(rng, 2000)
    res = position(ring4, forward(ring4, X), method="angle", sigma=1e-5)
    assert np.all(np.isfinite(res.geometry)) and np.all(res.geometry > 0.5)
    np.testing.assert_allclose(res.condition, np.sqrt(8) * res.geometry, rtol=1e-9)


def test_input_errors(ring4) -> None:
    th = np.zeros((3, 4, 2))
    with pytest.raises(DataError, match="shape"):
        position(ring4, np.zeros((3, 3, 2)))
    with pytest.raises(DataError, match="infinite"):
        position(ring4, np.full((3, 4, 2), np.inf))
    with pytest.raises(DataError, match="unknown method"):
        position(ring4, th, method="magic")  # type: ignore[arg-type]
    with pytest.raises(DataError, match="reference"):
        position(ring4, th, method="angle-dynamic")
    with pytest.raises(DataError, match="sigma"):
        position(ring4, th, method="angle-fixed")
    with pytest.raises(DataError, match="> 0"):
        position(ring4, th, method="angle-fixed", sigma=0.0)
    with pytest.raises(DataError, match="sigma"):
        position(ring4, th, method="angle-fixed", sigma=np.ones((3, 3)))
