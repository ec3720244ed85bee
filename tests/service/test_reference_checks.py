"""E_n at reference points: a correct covariance passes 95 % of points, not 74 %."""

from __future__ import annotations

import numpy as np

from schemas.sessions import ReferencePoint
from service.usecases.runners.common import reference_checks


def test_en_has_95_percent_acceptance_for_a_correct_covariance():
    rng = np.random.default_rng(0)
    n = 20000
    A = rng.normal(size=(n, 3, 3)) * 0.01
    cov = A @ A.transpose(0, 2, 1) + 1e-6 * np.eye(3)
    truth = rng.uniform(-1000, 1000, (n, 3))
    err = np.einsum("kij,kj->ki", np.linalg.cholesky(cov), rng.normal(size=(n, 3)))
    refs = [ReferencePoint(index=i, coordinates=tuple(truth[i]), uncertainty=1e-9)
            for i in range(n)]
    checks = reference_checks(truth + err, cov, refs, 1.0)
    en = np.array([c["en"] for c in checks])
    assert 0.94 < np.mean(en <= 1.0) < 0.96
    axes = np.array([c["en_axes"] for c in checks])
    assert 0.94 < np.mean(axes <= 1.0) < 0.96  # per coordinate: k = 2 is 95.4 %


def test_en_flags_an_error_of_five_sigma():
    cov = np.eye(3)[None] * 0.01**2
    refs = [ReferencePoint(index=0, coordinates=(0.0, 0.0, 0.0), uncertainty=1e-9)]
    (c,) = reference_checks(np.array([[0.05, 0.0, 0.0]]), cov, refs, 1.0)
    assert c["en"] > 1.5 and c["en_axes"][0] > 2.4 and abs(c["error_norm"] - 0.05) < 1e-12
