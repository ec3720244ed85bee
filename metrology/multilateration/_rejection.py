"""Robust estimation and gross-error rejection of a self-calibration.

* :func:`irls` - Huber re-weighting (IRLS) on the normalised residuals;
* :func:`data_snooping` - iterative data snooping: the largest |w| above the critical value
  is removed (a reading, or a whole target without local redundancy) and the network
  re-solved;
* :func:`readmit_rejected` - readings rejected while other gross errors were still present
  are re-tested against the final solution and put back if they fit;
* :func:`pick_in_target`, :func:`readmit` - the single decisions of those loops.

The loops work on a :class:`Adjustment`, the evolving state of the solution.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from metrology.adjustment.robust import huber_weights
from metrology.adjustment.schur import schur_lm
from metrology.errors import DataError
from metrology.multilateration._checks import check_counts
from metrology.multilateration._problem import Problem
from metrology.multilateration._solve import scatter, solve_active
from metrology.multilateration._stats import Stats
from metrology.multilateration.model import Model

if TYPE_CHECKING:
    from metrology.multilateration.selfcal import SelfCalOptions


def irls(prob: Problem, q: np.ndarray, T: np.ndarray, w0: np.ndarray, active: np.ndarray,
          opts: SelfCalOptions, st: Stats, max_rounds: int = 30
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Stats, int]:
    """Huber IRLS: weights w0 * huber(w-test / ..) until the factors settle (< 1e-3)."""
    factor = np.ones_like(w0)
    extra = 0
    for _ in range(max_rounds):
        # normalised by the a-priori sigma and the redundancy at the current weights
        z = np.where(w0 > 0, st.r * np.sqrt(w0) / np.sqrt(np.clip(
            np.nan_to_num(st.redundancy, nan=1.0), 1e-10, None)), np.nan)
        new = np.where(w0 > 0, huber_weights(z, opts.huber_k), 1.0)
        change = float(np.max(np.abs(new - factor)))
        factor = new
        w = w0 * factor
        fit = solve_active(prob, w, q, T, active, opts)
        extra += int(fit.iterations)
        q, T = scatter(prob, fit, q, T, active)
        st = Stats.compute(prob, q, T, w, active)
        if change < 1e-3:
            break
    return q, T, factor, st, extra


def pick_in_target(prob: Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray,
                    active: np.ndarray, st: Stats, j: int, k: int, opts: SelfCalOptions
                    ) -> tuple[int, list[dict[str, Any]]]:
    """Which reading of target j to reject: w-tests of one target can be strongly
    correlated, so the largest |w| need not sit on the erroneous reading. Every reading of
    the target with |w| >= 0.8 max |w| is tried (one batched re-solve) and the one whose
    removal leaves the smallest v^T W v is chosen. Returns (slot, tried alternatives)."""
    wj = np.abs(np.where(w[j] > 0, st.w_test[j], 0.0))
    cands = np.flatnonzero(wj >= 0.8 * wj[k])
    if cands.size <= 1:
        return k, []
    idx = np.flatnonzero(active)
    row = int(np.searchsorted(idx, j))
    wa = np.repeat(w[active][None], cands.size, axis=0)
    wa[np.arange(cands.size), row, cands] = 0.0
    sub = Problem(prob.y[active], prob.sig[active], prob.valid[active], prob.n, prob.absolute,
                   prob.cols)
    model = Model(sub.y, prob.n, prob.absolute, np.zeros(3 * prob.n + 3), prob.cols)
    th0 = np.broadcast_to(q[prob.cols], (cands.size, len(prob.cols)))
    P0 = np.broadcast_to(T[active], (cands.size, *T[active].shape))
    fit = schur_lm(model, th0, P0, wa, max_iterations=opts.max_iterations, xtol=opts.tolerance)
    cost = np.where(fit.status > 0, fit.cost, np.inf)
    best = int(np.argmin(cost))
    alts = [{"station": int(c % prob.n), "w": float(st.w_test[j, c]),
             "vtpv_after_removal": float(cost[i])} for i, c in enumerate(cands)]
    return int(cands[best]), alts


def readmit(prob: Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray, active: np.ndarray,
             st: Stats, rejected: list[dict[str, Any]], crit: float, sg: np.ndarray
             ) -> tuple[int, tuple[int, int]] | None:
    """The rejected single reading that fits the current solution best, if |w| <= crit.

    Predicted residual v = observed - computed with variance sigma^2 + a^T Q a (the reading
    is not in the adjustment). Returns (index in ``rejected``, (row, slot)) or None.
    """
    best = None
    for idx, e in enumerate(rejected):
        if e.get("station") is None:
            continue
        j = e["target"]
        k = e["station"] + (prob.n if e.get("kind") == "absolute" else 0)
        if not active[j]:
            continue
        model = Model(prob.y[j:j + 1], prob.n, prob.absolute, np.zeros(3 * prob.n + 3),
                      prob.cols)
        r, Jt, Js = model(q[prob.cols], T[j][None])
        row = int(np.searchsorted(np.flatnonzero(active), j))
        cov = st.cov_a
        u = Jt[0, k]
        z = Js[0, k] - u @ cov.E[row]
        var = sg[j, k] ** 2 + u @ cov.Cinv[row] @ u + z @ cov.Qss @ z
        wv = abs(float(r[0, k])) / np.sqrt(var)
        if wv <= crit and (best is None or wv < best[0]):
            best = (wv, idx, (j, k))
    return None if best is None else (best[1], best[2])


@dataclass
class Adjustment:
    """The evolving solution while re-weighting and rejecting gross errors (321 frame)."""

    q: np.ndarray  # (3n + 3,) stations and home point
    T: np.ndarray  # (m, 3) targets (NaN where dropped)
    w: np.ndarray  # (m, K) weights in use: w0 x Huber factors, 0 where rejected / absent
    w0: np.ndarray  # (m, K) a-priori weights, 0 where rejected / absent
    factor: np.ndarray  # (m, K) Huber factors (1 without re-weighting)
    active: np.ndarray  # (m,) bool, targets still in the adjustment
    st: Stats  # statistics at (q, T, w)
    history: list[tuple[int, float, float]]  # (iteration, cost, step norm)
    iterations: int
    status: int
    pdop: np.ndarray | None  # target PDOP of the lean solver, None once re-solved
    rejected: list[dict[str, Any]] = field(default_factory=list)


def reweight(prob: Problem, adj: Adjustment, opts: SelfCalOptions) -> None:
    """Huber IRLS from the current statistics; updates ``adj`` in place."""
    adj.pdop = None
    adj.q, adj.T, adj.factor, adj.st, extra = irls(prob, adj.q, adj.T, adj.w0, adj.active,
                                                   opts, adj.st)
    adj.w = adj.w0 * adj.factor
    adj.iterations += extra


def _resolve(prob: Problem, adj: Adjustment, opts: SelfCalOptions) -> None:
    """Re-solve over the active targets at the weights in use (history continued)."""
    adj.pdop = None
    fit2 = solve_active(prob, adj.w, adj.q, adj.T, adj.active, opts)
    adj.history.extend((adj.iterations + i, c, s) for i, c, s in fit2.history[1:])
    adj.iterations += int(fit2.iterations)
    adj.status = int(fit2.status)
    adj.q, adj.T = scatter(prob, fit2, adj.q, adj.T, adj.active)
    adj.st = Stats.compute(prob, adj.q, adj.T, adj.w, adj.active)


def data_snooping(prob: Problem, adj: Adjustment, opts: SelfCalOptions, crit: float,
                  max_rejections: int) -> None:
    """Iterative data snooping; updates ``adj`` in place (``adj.rejected`` lists removals).

    The largest |w| above ``crit`` is removed - one reading, or the whole target when its
    local redundancy is at most 1 - and the network re-solved (re-weighted again with
    Huber), until nothing exceeds ``crit``, ``max_rejections`` is reached or a further
    removal would make the network under-determined.
    """
    n = prob.n
    y = prob.y
    while len(adj.rejected) < max_rejections:
        st = adj.st
        wabs = np.where(adj.w > 0, np.abs(st.w_test), np.nan)
        if not np.isfinite(wabs).any():
            break
        j, k = np.unravel_index(int(np.nanargmax(wabs)), wabs.shape)
        wmax = float(wabs[j, k])
        if wmax <= crit:
            break
        n_valid_j = int((adj.w[j] > 0).sum())
        w_try = adj.w.copy()
        act_try = adj.active.copy()
        if n_valid_j - 3 <= 1:
            entry = {"target": int(j), "station": None, "w": float(st.w_test[j, k]),
                     "value": None, "kind": "target",
                     "reason": f"target has local redundancy {n_valid_j - 3}: the gross error "
                               "cannot be attributed to one reading, the whole target is "
                               "dropped", "max_station": int(k % n)}
            w_try[j] = 0.0
            act_try[j] = False
        else:
            k, alternatives = pick_in_target(prob, adj.q, adj.T, adj.w, adj.active, st, j, k,
                                             opts)
            entry = {"target": int(j), "station": int(k % n), "w": float(st.w_test[j, k]),
                     "value": float(y[j, k]), "kind": "absolute" if k >= n else "relative",
                     "residual": float(st.r[j, k])}
            if alternatives:
                entry["alternatives"] = alternatives
            w_try[j, k] = 0.0
        try:
            check_counts(w_try > 0, n, act_try, y.shape[1])
        except DataError:
            break  # rejecting more would make the network under-determined
        adj.w, adj.active = w_try, act_try
        adj.w0 = np.where(w_try > 0, adj.w0, 0.0)
        adj.rejected.append(entry)
        _resolve(prob, adj, opts)
        if opts.robust == "huber":
            reweight(prob, adj, opts)


def readmit_rejected(prob: Problem, adj: Adjustment, opts: SelfCalOptions, crit: float
                     ) -> None:
    """Put back rejected readings that fit the final solution (|w| <= ``crit``), best
    first, re-solving after each; updates ``adj`` in place."""
    sg = prob.sig
    for _round in range(len(adj.rejected)):
        back = readmit(prob, adj.q, adj.T, adj.w, adj.active, adj.st, adj.rejected, crit, sg)
        if back is None:
            break
        idx, (j, k) = back
        adj.w = adj.w.copy()
        adj.w[j, k] = 1.0 / sg[j, k] ** 2
        adj.w0 = adj.w0.copy()
        adj.w0[j, k] = adj.w[j, k]
        adj.rejected.pop(idx)
        _resolve(prob, adj, opts)
