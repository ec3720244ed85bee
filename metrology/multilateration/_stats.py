"""Residual statistics of a self-calibration at a solution.

:class:`Stats` holds residuals, the Schur covariance factors, redundancy numbers and Baarda's
w-tests over the active targets, either from the lean solver's kept factors
(:meth:`Stats.from_fast`) or evaluated afresh (:meth:`Stats.compute`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from metrology.adjustment.schur import SchurCovariance, hat_diagonal, schur_covariance
from metrology.adjustment.statistics import redundancy_numbers, standardised_residuals
from metrology.multilateration._fast import FastFit, FastProblem, fast_statistics
from metrology.multilateration._problem import Problem
from metrology.multilateration.model import Model


@dataclass
class Stats:
    """Residual statistics at a solution (321 parameterisation, active targets only)."""

    r: np.ndarray  # (m, K) residuals (0 where unused)
    Jt: np.ndarray | None
    Js: np.ndarray | None
    cov_a: Any  # SchurCovariance over active targets
    h: np.ndarray  # (m, K)
    redundancy: np.ndarray  # (m, K) NaN where unused
    w_test: np.ndarray  # (m, K)
    vtpv: float
    dof: int
    pdop: np.ndarray | None = None  # (m,) target PDOP when computed on the way

    @classmethod
    def from_fast(cls, fprob: FastProblem, fit: FastFit) -> Stats:
        """Statistics of a :class:`FastFit` (all targets active) from its kept factors."""
        fs = fast_statistics(fprob, fit)
        cov = SchurCovariance(fs.Qss, fs.Qtt, fit.E, fit.Cinv)
        red = 1.0 - fs.h
        np.clip(red, 0.0, 1.0, out=red)
        with np.errstate(divide="ignore", invalid="ignore"):
            wt = fs.rw / np.sqrt(red)
        if red.min() <= 1e-10:
            wt[red <= 1e-10] = np.nan
        if not fprob.all_valid:
            unused = ~fprob.valid
            red[unused] = np.nan
            wt[unused] = np.nan
        dof = int(np.count_nonzero(fprob.valid)) - 3 * fprob.m - fprob.p
        return cls(fit.r, None, None, cov, fs.h, red, wt, float(fit.cost), dof, fs.pdop)

    @classmethod
    def compute(cls, prob: Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray,
                active: np.ndarray) -> Stats:
        m = T.shape[0]
        model = Model(prob.y[active], prob.n, prob.absolute, np.zeros(3 * prob.n + 3),
                      prob.cols)
        wa = w[active]
        r_a, Jt_a, Js_a = model(q[prob.cols], T[active])
        cov = schur_covariance(Jt_a, Js_a, wa)
        h_a = hat_diagonal(Jt_a, Js_a, wa, cov)
        K = prob.K
        r = np.zeros((m, K))
        r[active] = r_a
        h = np.zeros((m, K))
        h[active] = h_a
        used = w > 0
        red = np.where(used, redundancy_numbers(h), np.nan)
        sig_eff = np.where(used, 1.0 / np.sqrt(np.where(used, w, 1.0)), np.nan)
        wt = standardised_residuals(np.where(used, r, 0.0), sig_eff, np.where(used, red, 0.0))
        wt = np.where(used, wt, np.nan)
        vtpv = float(np.sum(wa * r_a * r_a))
        dof = int(used.sum()) - 3 * int(active.sum()) - len(prob.cols)
        Jt = np.zeros((m, K, 3))
        Jt[active] = Jt_a
        Js = np.zeros((m, K, len(prob.cols)))
        Js[active] = Js_a
        return cls(r, Jt, Js, cov, h, red, wt, vtpv, dof)
