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

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import special

from metrology.adjustment.robust import huber_weights
from metrology.adjustment.schur import schur_lm
from metrology.adjustment.statistics import baarda_critical
from metrology.errors import DataError
from metrology.multilateration._checks import check_counts
from metrology.multilateration._problem import Problem
from metrology.multilateration._solve import scatter, solve_active
from metrology.multilateration._start import robust_s0
from metrology.multilateration._stats import Stats
from metrology.multilateration.model import Model, linear_trilateration, unpack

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


@dataclass
class SnoopingOutcome:
    """Why data snooping stopped.

    stop : "no_gross_error" (no test above its critical value), "max_rejections",
        "redundancy" (a further removal would consume more than
        ``max_rejected_redundancy`` of the initial redundancy or leave fewer than
        ``min_dof`` degrees of freedom) or "under_determined".
    limit_reached : True when a limit stopped it while a test still exceeded its critical
        value (a gross error may remain).
    statistic : the largest test statistic (|w| scale) when it stopped; ``location`` its
        target / station.
    dof_initial, dof_removed : redundancy before snooping and consumed by the removals.
    """

    stop: str = "no_gross_error"
    limit_reached: bool = False
    statistic: float | None = None
    location: dict[str, Any] | None = None
    dof_initial: int = 0
    dof_removed: int = 0
    readmitted: list[dict[str, Any]] = field(default_factory=list)
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"stop": self.stop, "limit_reached": self.limit_reached,
                "statistic": self.statistic, "location": self.location,
                "dof_initial": self.dof_initial, "dof_removed": self.dof_removed,
                "readmitted": list(self.readmitted), "message": self.message}


def target_group_tests(prob: Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray,
                        active: np.ndarray, st: Stats) -> tuple[np.ndarray, np.ndarray]:
    """Group test of every active target's readings: (T (m,), f (m,)), NaN / 0 elsewhere.

    T_j = v_j^T W_j^(1/2) (I - H_jj)^+ W_j^(1/2) v_j with H the hat matrix: the test of
    the hypothesis that target j's readings carry arbitrary gross errors, i.e. the drop of
    v^T W v when the target is removed (exact for the linearised model), chi-square with
    f_j = (readings of the target) - 3 degrees of freedom under H0. With 4 stations a
    target has f = 1, and sqrt(T_j) is the largest |w| of any combination of errors in
    that target (at least the largest single-reading |w|): the statistic that says *which
    target* is wrong, where the single readings' w-tests of a target whose stations are
    distorted by a gross error elsewhere can be large, too.
    """
    m = T.shape[0]
    Tout = np.full(m, np.nan)
    fout = np.zeros(m, dtype=int)
    if not active.any():
        return Tout, fout
    model = Model(prob.y[active], prob.n, prob.absolute, np.zeros(3 * prob.n + 3), prob.cols)
    r, Jt, Js = model(q[prob.cols], T[active])
    wa = w[active]
    sw = np.sqrt(wa)
    at = Jt * sw[..., None]
    as_ = Js * sw[..., None]
    cov = st.cov_a
    Z = as_ - at @ cov.E
    H = at @ cov.Cinv @ at.transpose(0, 2, 1) + Z @ cov.Qss @ Z.transpose(0, 2, 1)
    K = H.shape[-1]
    M = np.eye(K)[None] - H
    M = 0.5 * (M + M.transpose(0, 2, 1))
    ev, U = np.linalg.eigh(M)
    rw = r * sw
    proj = np.einsum("mkl,mk->ml", U, rw)
    keep = ev > 1e-9
    Tj = np.where(keep, proj * proj / np.where(keep, ev, 1.0), 0.0).sum(-1)
    used = wa > 0
    f = keep.sum(-1) - (~used).sum(-1)  # unused slots are eigenvalue-1 directions of I - H
    Tout[active] = Tj
    fout[active] = np.maximum(f, 0)
    return Tout, fout


@dataclass
class TargetSet:
    """The best set of k whole targets to remove (see :func:`target_sets`)."""

    targets: tuple[int, ...]
    statistic: float  # T_G: drop of v^T W v when they are removed (chi-square, k dof)
    max_w_after: float  # largest |w| of the remaining low-redundancy targets after it


_MAX_SUBSETS = 5000  # per size; beyond it the best set is found by greedy + swaps


def target_sets(prob: Problem, adj: Adjustment, kmax: int) -> Iterator[TargetSet]:
    """Best sets of k = 0..kmax targets of local redundancy 1 to remove, jointly.

    Removing targets one by one by the largest test fails when several gross errors
    are present in a network with little redundancy (4 stations): their influence on the
    stations makes *innocent* targets' tests the largest (swamping), while the erroneous
    ones look fine (masking). Here every set G of such targets is judged jointly
    (linearised at the current solution, exact for the linear model): each target's
    weighted residuals lie in the 1-D complement of its own three columns, s_j = n_j^T
    W^(1/2) v_j, with cofactor matrix Sigma = I - g Q_ss g^T (g_j = n_j^T Z_j, Z the
    system rows reduced by the target's own), and T_G = s_G^T Sigma_GG^-1 s_G is the drop
    of v^T W v when G goes; the remaining targets' w-tests after it are
    s_r' / sqrt(Sigma'_rr) with the conditioned s' and Sigma'. For each k the set with the
    largest T_G (all sets of that size when there are at most 5000, else greedy
    additions improved by swaps). Yields one :class:`TargetSet` per k = 0, 1, ..., lazily
    (the caller stops at the first that explains the data)."""
    st = adj.st
    n_used = (adj.w > 0).sum(axis=1)
    cand = np.flatnonzero(adj.active & (n_used - 3 == 1))
    if cand.size == 0:
        return
    idx = np.flatnonzero(adj.active)
    rows = np.searchsorted(idx, cand)
    model = Model(prob.y[cand], prob.n, prob.absolute, np.zeros(3 * prob.n + 3), prob.cols)
    r, Jt, Js = model(adj.q[prob.cols], adj.T[cand])
    sw = np.sqrt(adj.w[cand])
    at = Jt * sw[..., None]
    as_ = Js * sw[..., None]
    cov = st.cov_a
    Z = as_ - at @ cov.E[rows]
    # n_j spans the (1-D) complement of the target's 3 columns within its used slots:
    # P_j = diag(used) - at (at^T at)^-1 at^T = n_j n_j^T
    P = np.zeros((cand.size, prob.K, prob.K))
    P[:, np.arange(prob.K), np.arange(prob.K)] = (sw > 0)
    P -= at @ np.linalg.solve(at.transpose(0, 2, 1) @ at, at.transpose(0, 2, 1))
    col = np.argmax(np.einsum("ckk->ck", P), axis=1)
    N = np.take_along_axis(P, col[:, None, None], axis=2)[..., 0]
    N /= np.clip(np.linalg.norm(N, axis=1, keepdims=True), 1e-300, None)
    sv = np.einsum("ck,ck->c", N, r * sw)
    g = np.einsum("ck,ckp->cp", N, Z)
    Sig = np.eye(cand.size) - g @ cov.Qss @ g.T
    c = cand.size
    d = np.sqrt(np.clip(np.diag(Sig), 1e-300, None))
    w_all = sv / d
    prev = TargetSet((), 0.0, float(np.max(np.abs(w_all))))
    yield prev
    kmax = min(kmax, c - 1)
    for k in range(1, kmax + 1):
        if math.comb(c, k) <= _MAX_SUBSETS:
            G = np.array(list(itertools.combinations(range(c), k)), dtype=int)
        else:
            G = _greedy_sets(Sig, sv, k, prev.targets, cand)
        SGG = Sig[G[:, :, None], G[:, None, :]]  # (S, k, k)
        sG = sv[G]  # (S, k)
        try:
            x = np.linalg.solve(SGG, sG[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        TG = np.einsum("sk,sk->s", sG, x)
        SrG = Sig[:, G].transpose(1, 0, 2)  # (S, c, k)
        s_after = sv[None] - np.einsum("sck,sk->sc", SrG, x)
        Y = np.linalg.solve(SGG, SrG.transpose(0, 2, 1))  # (S, k, c)
        var_after = np.diag(Sig)[None] - np.einsum("sck,skc->sc", SrG, Y)
        with np.errstate(invalid="ignore", divide="ignore"):
            w_after = np.abs(s_after) / np.sqrt(np.clip(var_after, 1e-300, None))
        mask = np.zeros_like(w_after, dtype=bool)
        np.put_along_axis(mask, G, True, axis=1)
        w_after[mask] = 0.0
        b = int(np.argmax(np.where(np.isfinite(TG), TG, -np.inf)))
        prev = TargetSet(tuple(int(cand[i]) for i in G[b]), float(TG[b]),
                         float(np.nanmax(w_after[b])))
        yield prev


def _greedy_sets(Sig: np.ndarray, sv: np.ndarray, k: int, prev: tuple[int, ...],
                 cand: np.ndarray) -> np.ndarray:
    """Candidate sets of size k when there are too many to try all: the previous best
    set plus each other target, and its 1-swaps (S, k)."""
    pos = {int(t): i for i, t in enumerate(cand)}
    base = [pos[t] for t in prev]
    others = [i for i in range(cand.size) if i not in base]
    sets = [sorted([*base, o]) for o in others]
    for drop in range(len(base)):
        keep = base[:drop] + base[drop + 1:]
        for o1, o2 in itertools.combinations(others, 2):
            sets.append(sorted([*keep, o1, o2]))
            if len(sets) > _MAX_SUBSETS:
                break
    return np.array(sets[:_MAX_SUBSETS], dtype=int)


def group_critical(alpha: float, f: int) -> float:
    """Critical value of a chi-square(f) group test at level ``alpha`` on the |w| scale
    (sqrt of the quantile; for f = 1 Baarda's two-sided normal quantile)."""
    return _group_critical(float(alpha), int(f))


@lru_cache(maxsize=64)
def _group_critical(alpha: float, f: int) -> float:
    return float(np.sqrt(special.chdtri(f, alpha)))


def _largest_test(prob: Problem, adj: Adjustment, opts: SelfCalOptions, crit: float
                  ) -> tuple[float, int, int, bool, float] | None:
    """The largest test over the active network, on the |w| scale:
    (statistic / critical value, target, slot, whole_target, statistic).

    Readings of targets with local redundancy >= 2 are tested one by one (Baarda's w);
    a target with local redundancy 1 as a group (:func:`target_group_tests`), since a
    gross error in it cannot be attributed to one reading and the whole target goes."""
    st = adj.st
    n_used = (adj.w > 0).sum(axis=1)
    low = adj.active & (n_used - 3 <= 1)
    best: tuple[float, int, int, bool, float] | None = None
    single = adj.active & ~low
    if single.any():
        wabs = np.where((adj.w > 0) & single[:, None], np.abs(st.w_test), np.nan)
        if np.isfinite(wabs).any():
            j, k = np.unravel_index(int(np.nanargmax(wabs)), wabs.shape)
            v = float(wabs[j, k])
            best = (v / crit, int(j), int(k), False, v)
    if low.any():
        Tg, fg = target_group_tests(prob, adj.q, adj.T, adj.w, adj.active, st)
        testable = low & (fg >= 1) & np.isfinite(Tg)
        if testable.any():
            crits = np.array([group_critical(opts.alpha, int(f)) if t else np.inf
                              for f, t in zip(fg, testable, strict=True)])
            ratio = np.where(testable, np.sqrt(np.clip(Tg, 0, None)) / crits, -np.inf)
            j = int(np.argmax(ratio))
            if best is None or ratio[j] > best[0]:
                wj = np.where(adj.w[j] > 0, np.nan_to_num(np.abs(st.w_test[j]), nan=0.0),
                              -1.0)
                k = int(np.argmax(wj))
                best = (float(ratio[j]), j, k, True, float(np.sqrt(max(Tg[j], 0.0))))
    return best


def _dof(prob: Problem, w: np.ndarray, active: np.ndarray) -> int:
    return int((w[active] > 0).sum()) - 3 * int(active.sum()) - len(prob.cols)


def _removal(prob: Problem, adj: Adjustment, best: tuple[float, int, int, bool, float],
             opts: SelfCalOptions) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """The removal the largest test ``best`` (of :func:`_largest_test`) asks for:
    (rejected entry, weights after it, active targets after it)."""
    n = prob.n
    st = adj.st
    _ratio, j, k, whole, stat = best
    n_valid_j = int((adj.w[j] > 0).sum())
    w_try = adj.w.copy()
    act_try = adj.active.copy()
    if whole:
        slots = np.flatnonzero(adj.w[j] > 0)
        entry = {"target": int(j), "station": None, "w": float(st.w_test[j, k]),
                 "value": None, "kind": "target",
                 "reason": f"target has local redundancy {n_valid_j - 3}: the gross error "
                           "cannot be attributed to one reading, the whole target is "
                           "dropped", "max_station": int(k % n),
                 "group_statistic": stat, "readings": [int(s) for s in slots]}
        w_try[j] = 0.0
        act_try[j] = False
    else:
        k, alternatives = pick_in_target(prob, adj.q, adj.T, adj.w, adj.active, st, j, k,
                                         opts)
        entry = {"target": int(j), "station": int(k % n), "w": float(st.w_test[j, k]),
                 "value": float(prob.y[j, k]), "kind": "absolute" if k >= n else "relative",
                 "residual": float(st.r[j, k])}
        if alternatives:
            entry["alternatives"] = alternatives
        w_try[j, k] = 0.0
    return entry, w_try, act_try


def _target_best(adj: Adjustment, j: int, Tg: np.ndarray
                 ) -> tuple[float, int, int, bool, float]:
    """A whole-target removal of target j in the form of :func:`_largest_test` (``Tg``
    the group statistics of :func:`target_group_tests`)."""
    wj = np.where(adj.w[j] > 0, np.nan_to_num(np.abs(adj.st.w_test[j]), nan=0.0), -1.0)
    return (0.0, int(j), int(np.argmax(wj)), True, float(np.sqrt(max(Tg[j], 0.0))))


def _limit(prob: Problem, w_try: np.ndarray, act_try: np.ndarray, dof0: int, frac: float,
           opts: SelfCalOptions) -> str | None:
    """Which limit a removal leading to (w_try, act_try) would break, or None."""
    dof_after = _dof(prob, w_try, act_try)
    if dof0 - dof_after > frac * dof0 or dof_after < opts.min_dof:
        return "redundancy"
    try:
        check_counts(w_try > 0, prob.n, act_try, prob.y.shape[1])
    except DataError:
        return "under_determined"  # rejecting more would make it under-determined
    return None


def explained_by_gross_errors(prob: Problem, w0: np.ndarray, q: np.ndarray, T: np.ndarray,
                              opts: SelfCalOptions, limit: float
                              ) -> tuple[bool, dict[str, Any], np.ndarray, np.ndarray,
                                         np.ndarray]:
    """Does a converged solution that looks like a wrong minimum (robust s0 > ``limit``)
    only carry a few large gross errors?

    With little local redundancy (4 stations: each target's readings have redundancy 1)
    a gross error of hundreds of sigma drags the stations, and with them most residuals,
    far beyond the noise, so the median-based s0 alone cannot tell it from a wrong
    minimum. The largest tests are removed one by one as data snooping would (group test
    for a target, w for a reading, within the same redundancy limits) until the robust s0
    of the rest is at most ``limit``: then the solution is explained by those gross
    errors. A wrong minimum leaves most residuals large whatever few are removed.
    Returns (explained, figures, q, targets (NaN where removed), active targets)."""
    m = T.shape[0]
    active = np.ones(m, bool)
    st = Stats.compute(prob, q, T, w0, active)
    adj = Adjustment(q=q.copy(), T=T.copy(), w=w0.copy(), w0=w0.copy(),
                     factor=np.ones_like(w0), active=active, st=st, history=[],
                     iterations=0, status=1, pdop=None)
    crit = baarda_critical(opts.alpha)
    dof0 = st.dof
    rs0 = float(robust_s0(prob, st.r, adj.w, st.dof))
    before = rs0
    removed: list[dict[str, Any]] = []
    if rs0 > limit:
        k_cap = min(math.floor(float(opts.max_rejected_redundancy) * dof0 + 1e-9),
                    dof0 - int(opts.min_dof))
        for ts in target_sets(prob, adj, max(k_cap, 0)):
            k = len(ts.targets)
            if k == 0:
                continue
            if math.sqrt(max(st.vtpv - ts.statistic, 0.0) / max(dof0 - k, 1)) <= limit:
                adj.w = adj.w.copy()
                adj.active = adj.active.copy()
                adj.w[list(ts.targets)] = 0.0
                adj.active[list(ts.targets)] = False
                removed.extend({"target": t, "station": None} for t in ts.targets)
                _resolve(prob, adj, opts)
                rs0 = float(robust_s0(prob, adj.st.r, adj.w, adj.st.dof))
                break
    while rs0 > limit:
        best = _largest_test(prob, adj, opts, crit)
        if best is None or not best[0] > 1.0:
            break
        entry, w_try, act_try = _removal(prob, adj, best, opts)
        if _limit(prob, w_try, act_try, dof0, float(opts.max_rejected_redundancy),
                  opts) is not None:
            break
        adj.w, adj.active = w_try, act_try
        removed.append({"target": entry["target"], "station": entry["station"]})
        _resolve(prob, adj, opts)
        if not adj.status > 0:
            break
        rs0 = float(robust_s0(prob, adj.st.r, adj.w, adj.st.dof))
    # explained: what remains fits the noise (the plain s0, not only its median)
    s0 = math.sqrt(adj.st.vtpv / max(adj.st.dof, 1))
    ok = bool(rs0 <= limit and s0 <= limit)
    return ok, {"robust_s0_before": before, "robust_s0_after_removals": rs0,
                "s0_after_removals": s0, "removed": removed, "plausible": ok}, \
        adj.q, adj.T, adj.active


def data_snooping(prob: Problem, adj: Adjustment, opts: SelfCalOptions, crit: float,
                  max_rejections: int, outcome: SnoopingOutcome | None = None
                  ) -> SnoopingOutcome:
    """Iterative data snooping; updates ``adj`` in place (``adj.rejected`` lists removals).

    The largest test above its critical value is removed - one reading (Baarda's w), or
    the whole target when its local redundancy is at most 1 (tested as a group, see
    :func:`target_group_tests`) - and the network re-solved (re-weighted again with
    Huber), until nothing exceeds its critical value or a limit is reached: at most
    ``max_rejections`` removals, the removals may consume at most
    ``opts.max_rejected_redundancy`` of the redundancy the network had before snooping
    and must leave at least ``opts.min_dof`` degrees of freedom, and the network must stay
    determined. Returns the :class:`SnoopingOutcome` (why it stopped).
    """
    out = outcome or SnoopingOutcome(dof_initial=adj.st.dof)
    dof0 = out.dof_initial
    frac = float(opts.max_rejected_redundancy)
    while True:
        best = _largest_test(prob, adj, opts, crit)
        if best is None or best[0] <= 1.0:
            out.stop, out.limit_reached = "no_gross_error", False
            out.statistic = None if best is None else best[4]
            break
        _ratio, j, k, whole, stat = best
        out.statistic = stat
        out.location = {"target": j, "station": None if whole else int(k % prob.n)}
        if len(adj.rejected) >= max_rejections:
            out.stop, out.limit_reached = "max_rejections", True
            break
        if whole:
            # targets of local redundancy 1: the smallest set whose joint removal leaves
            # no such target's test above the critical value (swamping / masking)
            k_cap = min(max_rejections - len(adj.rejected),
                        math.floor(frac * dof0 - (dof0 - adj.st.dof) + 1e-9),
                        adj.st.dof - int(opts.min_dof))
            pick = next((ts for ts in target_sets(prob, adj, max(k_cap, 0))
                         if ts.targets and ts.max_w_after <= crit), None)
            if pick is None:
                out.stop = ("max_rejections" if k_cap == max_rejections - len(adj.rejected)
                            else "redundancy")
                out.limit_reached = True
                break
            w_try, act_try = adj.w.copy(), adj.active.copy()
            w_try[list(pick.targets)] = 0.0
            act_try[list(pick.targets)] = False
            stop = _limit(prob, w_try, act_try, dof0, frac, opts)
            if stop is not None:
                out.stop, out.limit_reached = stop, True
                break
            entries = []
            Tg, _fg = target_group_tests(prob, adj.q, adj.T, adj.w, adj.active, adj.st)
            for jt in pick.targets:
                e, _w, _a = _removal(prob, adj, _target_best(adj, jt, Tg), opts)
                e["joint"] = {"targets": list(pick.targets), "statistic": pick.statistic,
                              "dof": len(pick.targets)}
                entries.append(e)
        else:
            entry, w_try, act_try = _removal(prob, adj, best, opts)
            stop = _limit(prob, w_try, act_try, dof0, frac, opts)
            if stop is not None:
                out.stop, out.limit_reached = stop, True
                break
            entries = [entry]
        adj.w, adj.active = w_try, act_try
        adj.w0 = np.where(w_try > 0, adj.w0, 0.0)
        adj.rejected.extend(entries)
        _resolve(prob, adj, opts)
        if opts.robust == "huber":
            reweight(prob, adj, opts)
    out.dof_removed = dof0 - adj.st.dof
    return out


def predicted_target_test(prob: Problem, q: np.ndarray, w_row: np.ndarray, st: Stats,
                           j: int, iterations: int = 10
                           ) -> tuple[float, int, np.ndarray] | None:
    """Group test of a target that is *not* in the adjustment against the solution q:
    (T, f, coordinates). The target is fitted with the system held at q (its readings
    ``w_row`` > 0), and T = rw^T [M (I + A_s Q_ss A_s^T) M]^+ rw with M the projector off
    the target's own columns: the residuals' covariance includes the system's
    uncertainty (the reading is predicted, not adjusted). Chi-square with f = readings - 3
    under H0; equal (linearised) to the group test the target would have in the
    adjustment. None if the target cannot be located."""
    n = prob.n
    S, H = unpack(q, n)
    used = w_row > 0
    if used.sum() < 4:
        return None
    yj = np.where(used, prob.y[j], np.nan)
    rho0 = np.linalg.norm(H - S, axis=1)
    rng = yj[:n] + rho0
    if prob.absolute:
        a = yj[n:]
        rng = np.where(np.isfinite(a), a, rng)
    P = linear_trilateration(S, rng[None], H[None])[0]
    model = Model(np.where(used, prob.y[j], np.nan)[None], n, prob.absolute,
                  np.zeros(3 * n + 3), prob.cols)
    th = q[prob.cols]
    sw = np.sqrt(np.where(used, w_row, 0.0))
    for _ in range(iterations):
        r, Jt, _Js = model(th, P[None])
        at = Jt[0] * sw[:, None]
        rw = r[0] * sw
        try:
            dP = np.linalg.solve(at.T @ at, at.T @ rw)
        except np.linalg.LinAlgError:
            return None
        P = P + dP
        if not np.all(np.isfinite(P)):
            return None
        if float(np.abs(dP).max()) <= 1e-12 * (1.0 + float(np.abs(P).max())):
            break
    r, Jt, Js = model(th, P[None])
    at = Jt[0] * sw[:, None]
    as_ = Js[0] * sw[:, None]
    rw = r[0] * sw
    K = rw.size
    try:
        M = np.eye(K) - at @ np.linalg.solve(at.T @ at, at.T)
    except np.linalg.LinAlgError:
        return None
    Cv = M @ (np.eye(K) + as_ @ st.cov_a.Qss @ as_.T) @ M
    Cv = 0.5 * (Cv + Cv.T)
    ev, U = np.linalg.eigh(Cv)
    keep = ev > 1e-9 * max(float(ev.max()), 1e-300)
    proj = U.T @ rw
    Tj = float(np.sum(np.where(keep, proj * proj / np.where(keep, ev, 1.0), 0.0)))
    f = int(keep.sum()) - int((~used).sum())
    return Tj, max(f, 0), P


def readmit_targets(prob: Problem, adj: Adjustment, opts: SelfCalOptions) -> list[dict]:
    """Put back whole targets whose removal was not needed: a target removed while other
    gross errors were still present (their influence inflated its group test) is tested
    against the current solution (:func:`predicted_target_test`) and re-admitted if it
    fits, best first, re-solving after each. Returns the re-admitted entries."""
    back: list[dict] = []
    sg = prob.sig
    for _round in range(len(adj.rejected)):
        best = None
        for idx, e in enumerate(adj.rejected):
            if e.get("kind") != "target":
                continue
            j = e["target"]
            slots = np.array(e.get("readings") or np.flatnonzero(prob.valid[j]), dtype=int)
            w_row = np.zeros(prob.K)
            w_row[slots] = 1.0 / sg[j, slots] ** 2
            res = predicted_target_test(prob, adj.q, w_row, adj.st, j)
            if res is None:
                continue
            Tj, f, P = res
            if f < 1:
                continue
            ratio = float(np.sqrt(max(Tj, 0.0))) / group_critical(opts.alpha, f)
            if ratio <= 1.0 and (best is None or ratio < best[0]):
                best = (ratio, idx, j, w_row, P, float(np.sqrt(max(Tj, 0.0))))
        if best is None:
            break
        _ratio, idx, j, w_row, P, stat = best
        adj.w = adj.w.copy()
        adj.w0 = adj.w0.copy()
        adj.w[j] = w_row
        adj.w0[j] = w_row
        adj.active = adj.active.copy()
        adj.active[j] = True
        adj.T = adj.T.copy()
        adj.T[j] = P
        e = adj.rejected.pop(idx)
        back.append({"target": int(j), "station": None, "kind": "target",
                     "removed_with": float(e.get("group_statistic", abs(e["w"]))),
                     "statistic_now": stat})
        _resolve(prob, adj, opts)
        if opts.robust == "huber":
            reweight(prob, adj, opts)
    return back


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
