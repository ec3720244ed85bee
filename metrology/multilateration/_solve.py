"""Levenberg-Marquardt solves of a self-calibration in the 321 parameterisation.

Thin helpers around :func:`metrology.adjustment.schur.schur_lm`: solve from (batched) start
values, re-solve over the active targets only and scatter the result back, and pick one
member of a batched fit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from metrology.adjustment.schur import SchurLMResult, schur_lm
from metrology.multilateration._problem import Problem
from metrology.multilateration.model import Model, pack, unpack

if TYPE_CHECKING:
    from metrology.multilateration.selfcal import SelfCalOptions


def solve(prob: Problem, w: np.ndarray, stations: np.ndarray, home: np.ndarray,
           targets: np.ndarray, opts: SelfCalOptions, max_iterations: int | None = None
           ) -> SchurLMResult:
    """LM in the 321 parameterisation from (batched) start values."""
    q = pack(stations, home)
    model = Model(prob.y, prob.n, prob.absolute, np.zeros(3 * prob.n + 3), prob.cols)
    return schur_lm(model, q[..., prob.cols], targets, w,
                    max_iterations=max_iterations or opts.max_iterations, xtol=opts.tolerance)


def solve_active(prob: Problem, w: np.ndarray, q: np.ndarray, T: np.ndarray,
                  active: np.ndarray, opts: SelfCalOptions) -> SchurLMResult:
    sub = Problem(prob.y[active], prob.sig[active], prob.valid[active], prob.n, prob.absolute,
                   prob.cols)
    S, H = unpack(q, prob.n)
    return solve(sub, w[active], S, H, T[active], opts)


def scatter(prob: Problem, fit: SchurLMResult, q: np.ndarray, T: np.ndarray,
             active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q2 = q.copy()
    q2[prob.cols] = fit.theta
    T2 = np.full_like(T, np.nan)
    T2[active] = fit.points
    return q2, T2


def q_of(prob: Problem, fit: SchurLMResult) -> np.ndarray:
    q = np.zeros((*fit.theta.shape[:-1], 3 * prob.n + 3))
    q[..., prob.cols] = fit.theta
    return q


def select(fit: SchurLMResult, k: int) -> SchurLMResult:
    return SchurLMResult(fit.theta[k], fit.points[k], fit.r[k], fit.Jt[k], fit.Js[k],
                         fit.cost[k], fit.status[k], fit.iterations[k], fit.history)
