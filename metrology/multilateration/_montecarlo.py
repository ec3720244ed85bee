"""GUM Supplement 1 Monte Carlo of a self-calibration (batched noisy re-solves)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from metrology._json import jsonable
from metrology.adjustment.schur import SchurCovariance, schur_lm
from metrology.multilateration._fast import frozen_newton
from metrology.multilateration._problem import Problem
from metrology.multilateration.model import Model, pack, rigid_fit, unpack

if TYPE_CHECKING:
    from metrology.multilateration.selfcal import SelfCalOptions


def monte_carlo(prob: Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray,
                 active: np.ndarray, opts: SelfCalOptions, rng: np.random.Generator,
                 Qss: np.ndarray, nominal: np.ndarray | None, pcols: np.ndarray,
                 cov321: SchurCovariance) -> dict[str, Any]:
    """GUM S1 Monte Carlo: N noisy copies of the data re-solved in one batch.

    ``cov321`` holds the Schur factors of the solution in the 321 parameterisation (over
    the active targets, at the final weights); the trials share them (:func:`frozen_newton`).
    """
    N = int(opts.monte_carlo_trials)
    n = prob.n
    ya = prob.y[active]
    wa = w[active]
    used = wa > 0
    sd = np.where(used, 1.0 / np.sqrt(np.where(used, wa, 1.0)), 0.0)
    ysim = ya + sd * rng.standard_normal((N, *ya.shape))
    ysim = np.where(used, ysim, np.nan)
    Ta = T[active]
    # every trial starts at the solution (GUM S1 practice for small perturbations) and is
    # iterated with the normal matrix frozen there and its own exact gradient
    theta, _P, status, _its = frozen_newton(ysim, wa, n, prob.absolute, prob.cols, q, Ta,
                                            cov321.Qss, cov321.E, cov321.Cinv,
                                            xtol=opts.tolerance)
    late = np.flatnonzero(status <= 0)
    if late.size:  # stragglers (large perturbations): the full Schur-LM on those trials
        model = Model(ysim[late], n, prob.absolute, np.zeros(3 * n + 3), prob.cols)
        fit = schur_lm(model, np.broadcast_to(q[prob.cols], (late.size, len(prob.cols))),
                       np.broadcast_to(Ta, (late.size, *Ta.shape)), wa,
                       max_iterations=opts.max_iterations, xtol=opts.tolerance)
        theta[late] = fit.theta
        status[late] = fit.status
    ok = status > 0
    qs = np.zeros((N, 3 * n + 3))
    qs[:, prob.cols] = theta
    if opts.datum == "free":
        S, H = unpack(qs, n)
        S_ref = unpack(q, n)[0]
        if nominal is not None:
            Rf, tf = rigid_fit(S_ref, np.asarray(nominal, float))
            S_ref = S_ref @ Rf.T + tf
        Rb, tb = rigid_fit(S, np.broadcast_to(S_ref, S.shape))
        S = S @ np.swapaxes(Rb, -1, -2) + tb[:, None, :]
        H = (Rb @ H[..., None])[..., 0] + tb
        qs = pack(S, H)
    vals = qs[ok][:, pcols]
    mc_sig = vals.std(axis=0, ddof=1) if ok.sum() > 1 else np.full(len(pcols), np.nan)
    lin = np.sqrt(np.clip(np.diag(Qss), 0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(lin > 0, mc_sig / lin, np.nan)
    return jsonable({"trials": N, "converged": int(ok.sum()), "sigmas": mc_sig,
                     "mean": vals.mean(axis=0) if ok.any() else None,
                     "linear_sigmas": lin, "ratio": ratio,
                     "note": "noise drawn with the a-priori sigmas; linear_sigmas are "
                             "a-priori (not s0-scaled)"})
