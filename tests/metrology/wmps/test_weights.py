"""Reference-receiver scatter and the nearest / idw weight rules."""

from __future__ import annotations

import numpy as np
import pytest

from metrology.errors import DataError
from metrology.wmps import ReferenceField, reference_sigma


def test_reference_sigma_recovers_scatter_across_the_2pi_wrap() -> None:
    rng = np.random.default_rng(1)
    true = np.array([[[1e-5, 3e-5], [2e-5, 5e-6]]])  # (1, t=2, 2)
    centre = np.array([[[2 * np.pi - 1e-5, 1.0], [1e-6, 3.0]]])  # two means at the wrap
    scans = centre[:, None] + rng.normal(size=(1, 4000, 2, 2)) * true[:, None]
    scans = np.mod(scans, 2 * np.pi)
    sig, mean, cnt = reference_sigma(scans)
    np.testing.assert_allclose(sig, true, rtol=0.05)
    assert np.all(np.abs(np.angle(np.exp(1j * (mean - centre)))) < 5e-6)
    assert np.all(cnt == 4000)


def test_reference_sigma_missing_scans() -> None:
    rng = np.random.default_rng(2)
    scans = 1.0 + rng.normal(0, 1e-5, (2, 10, 1, 2))
    scans[0, :8, 0, 1] = np.nan  # only 2 valid scans
    sig, _, cnt = reference_sigma(scans, min_scans=3)
    assert np.isnan(sig[0, 0, 1]) and cnt[0, 0, 1] == 2 and np.all(np.isfinite(sig[1]))
    with pytest.raises(DataError, match="shape"):
        reference_sigma(np.zeros((2, 10, 2)))


def test_nearest_and_idw_rules() -> None:
    pos = np.array([[0.0, 0, 0], [1000.0, 0, 0], [0, 2000.0, 0]])
    sig = np.array([1.0, 2.0, 3.0])[:, None, None] * np.ones((3, 2, 2)) * 1e-5
    refs = ReferenceField(pos, sig, np.full((3, 2, 2), 50))
    X = np.array([[100.0, 0, 0], [900.0, 10, 0], [10.0, 1900.0, 5.0], [500.0, 0, 0]])
    s, notes = refs.sigma_at(X, "nearest")
    np.testing.assert_allclose(s[:3, 0, 0], [1e-5, 2e-5, 3e-5])
    assert not notes
    si, _ = refs.sigma_at(np.vstack([pos, X[3:]]), "idw")
    np.testing.assert_allclose(si[:3, 1, 1], [1e-5, 2e-5, 3e-5])  # exact at the references
    # midway between refs 0 and 1 (ref 2 further away): variance-weighted blend
    d = np.linalg.norm(pos - X[3], axis=1)
    w = d**-2.0
    expect = np.sqrt(np.sum(w * (sig[:, 0, 0] ** 2)) / w.sum())
    assert si[3, 0, 0] == pytest.approx(expect)
    with pytest.raises(DataError, match="weight rule"):
        refs.sigma_at(X, "kriging")  # type: ignore[arg-type]


def test_plane_without_reference_falls_back_conservatively() -> None:
    pos = np.array([[0.0, 0, 0], [1000.0, 0, 0]])
    sig = np.array([[[1e-5, 2e-5]], [[3e-5, np.nan]]])
    refs = ReferenceField(pos, sig, np.full((2, 1, 2), 50))
    s, _ = refs.sigma_at(np.array([[990.0, 0, 0]]), "nearest")
    assert s[0, 0, 1] == pytest.approx(2e-5)  # nearest reference *that saw that plane*
    refs2 = ReferenceField(pos, np.where(np.isnan(sig), np.nan, sig) * [[[1, np.nan]]],
                           np.full((2, 1, 2), 50))
    s2, notes = refs2.sigma_at(np.array([[990.0, 0, 0]]), "nearest")
    assert s2[0, 0, 1] == pytest.approx(3e-5) and notes  # no one saw it: largest sigma, noted
    s3, notes3 = refs2.sigma_at(np.array([[990.0, 0, 0]]), "idw")
    assert s3[0, 0, 1] == pytest.approx(3e-5) and notes3


def test_floor_and_round_trip() -> None:
    refs = ReferenceField(np.zeros((1, 3)), np.full((1, 1, 2), 1e-9), np.full((1, 1, 2), 5),
                          floor=2e-6)
    s, _ = refs.sigma_at(np.ones((2, 3)))
    np.testing.assert_allclose(s, 2e-6)
    r2 = ReferenceField.from_dict(refs.to_dict())
    np.testing.assert_array_equal(r2.sigma, refs.sigma)
    with pytest.raises(DataError, match="usable"):
        ReferenceField(np.zeros((1, 3)), np.full((1, 1, 2), np.nan), np.zeros((1, 1, 2)))


def test_idw_and_nearest_weights_improve_positions_in_a_smooth_field() -> None:
    from metrology.wmps import position
    from metrology.wmps.simulate import SmoothSigma, ring_network, simulate_scans

    rng = np.random.default_rng(3)
    trs = ring_network(4, rng)
    lo, hi = np.array([1000.0, 1000.0, 300.0]), np.array([5000.0, 5000.0, 2500.0])
    centres = rng.uniform(lo, hi, (12, 3))
    smap = SmoothSigma(centres, rng.uniform(4e-6, 6e-5, (12, 4, 2)), scale=1200.0)
    refs = ReferenceField.from_scans(simulate_scans(trs, centres, smap, rng, n_scans=300),
                                     centres)
    X = rng.uniform(lo, hi, (4000, 3))
    th = simulate_scans(trs, X, smap, rng)
    err = {}
    for name, kw in (("angle", {}), ("nearest", {"weight_rule": "nearest"}),
                     ("idw", {"weight_rule": "idw"})):
        method = "angle" if name == "angle" else "angle-dynamic"
        res = position(trs, th, method=method, references=refs, **kw)  # type: ignore[arg-type]
        assert np.all(res.ok)
        err[name] = float(np.mean(np.linalg.norm(res.positions - X, axis=1)))
    best = float(np.mean(np.linalg.norm(
        position(trs, th, method="angle-fixed", sigma=smap(X)).positions - X, axis=1)))
    print(f"\nsmooth field, mean 3D error (mm): {err}, true-sigma weights {best:.4f}")
    assert err["nearest"] < err["angle"] and err["idw"] < err["angle"]
    assert best <= min(err.values()) * 1.02
