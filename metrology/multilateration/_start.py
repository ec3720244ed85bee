"""Start values of a self-calibration.

* start targets by linear trilateration (:func:`start_targets`), from ranges implied by the
  data and a start layout;
* home point estimated with the stations held fixed, several candidates at once
  (:func:`estimate_home`);
* alternative layouts for the multi-start (:func:`restart_layouts`) and the plausibility
  test of a converged start (:func:`assess`, :func:`assess_fast`: a median-based s0 flags a
  wrong local minimum).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterator
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.linalg import lapack

from metrology.adjustment.schur import SchurLMResult, schur_lm
from metrology.errors import GeometryError
from metrology.multilateration._fast import FastFit, FastProblem, fast_lm
from metrology.multilateration._problem import Problem
from metrology.multilateration.model import (
    Model,
    frame_321,
    linear_trilateration,
    out_of_plane_spread,
    pack,
)

if TYPE_CHECKING:
    from metrology.multilateration.selfcal import SelfCalOptions

_dposv = lapack.dposv


def ranges(prob: Problem, stations: np.ndarray, home: np.ndarray, y: np.ndarray | None = None
            ) -> np.ndarray:
    """Absolute ranges per target and station implied by the data and a start layout."""
    n = prob.n
    yy = prob.y if y is None else y
    yv = np.where(prob.valid, yy, np.nan)
    rho0 = np.linalg.norm(home[..., None, :] - stations, axis=-1)  # (..., n)
    rng = yv[..., :n] + rho0[..., None, :]
    if prob.absolute:
        a = yv[..., n:]
        rng = np.where(np.isfinite(a), a, rng)
    return rng


_HOME_OFFSETS = (-0.5, 0.5)  # x the layout's RMS extent, along each principal axis
HOME_CANDIDATES = 1 + 3 * len(_HOME_OFFSETS)  # rows of home_candidates


def home_candidates(stations: np.ndarray) -> np.ndarray:
    """Start values for the home point when none is given: (..., HOME_CANDIDATES, 3), the
    station centroid first, then +- half the layout's RMS extent along its principal axes."""
    c = stations.mean(axis=-2)
    X = stations - c[..., None, :]
    _u, s, vt = np.linalg.svd(X, full_matrices=False)
    ext = np.sqrt((s ** 2).sum(-1) / stations.shape[-2])[..., None]
    cands = [c]
    for k in range(3):
        for f in _HOME_OFFSETS:
            cands.append(c + f * ext * vt[..., k, :])
    return np.stack(cands, axis=-2)


def lean_home_starts(stations: np.ndarray) -> Iterator[np.ndarray | None]:
    """The rows of :func:`home_candidates` for one layout (n, 3), lazily: None first (the
    centroid, :func:`estimate_home_lean`'s default), the others computed only if asked for
    (the common case needs the first one only)."""
    yield None
    yield from home_candidates(stations)[1:]


def start_targets(prob: Problem, stations: np.ndarray, home: np.ndarray) -> np.ndarray:
    if stations.ndim == 2 and prob.all_valid:
        T = start_targets_complete(prob, stations, home)
        if T is not None:
            return T
    rng = ranges(prob, stations, home)
    return linear_trilateration(stations, rng, home[..., None, :])


def start_targets_complete(prob: Problem, stations: np.ndarray, home: np.ndarray
                            ) -> np.ndarray | None:
    """:func:`linear_trilateration` for one layout when every reading is present: the
    design [-2 (B_i - c), 1] is then the same for all targets (one 4x4 solve for all).
    Ranges from the absolute distances where given. None if the 4x4 system is singular."""
    n = prob.n
    c = stations.mean(axis=0)
    Bc = stations - c
    A = np.empty((n, 4))
    A[:, :3] = -2.0 * Bc
    A[:, 3] = 1.0
    d0 = home - stations
    rho0 = np.sqrt(np.einsum("ni,ni->n", d0, d0))
    if prob.absolute:
        rng = prob.y[:, n:] * prob.y[:, n:]
    else:
        rng = prob.y + rho0
        rng *= rng
    rng -= np.einsum("ni,ni->n", Bc, Bc)
    N = A.T @ A
    cf, x, info = _dposv(N, A.T @ rng.T)
    if info != 0:
        return None
    # the general routine's regularity test: det of the trace-scaled matrix, here from
    # the Cholesky factor (det N = prod(diag L)^2)
    dg = cf.diagonal().tolist()
    tr = float(N.trace())
    if not abs((dg[0] * dg[1] * dg[2] * dg[3] / (tr * tr)) ** 2) > 1e-14:
        return None
    return x[:3].T + c


def estimate_home(prob: Problem, stations: np.ndarray, w: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Home point and targets with the stations held fixed, batched over starts.

    stations (B, n, 3). Tries the candidates of :func:`home_candidates` at once and keeps
    the cheapest per start. Returns (home (B, 3), targets (B, m, 3)).
    """
    Bn = stations.shape[0]
    cand = home_candidates(stations)  # (B, H, 3)
    H = cand.shape[1]
    S = np.repeat(stations[:, None], H, axis=1)  # (B, H, n, 3)
    T0 = start_targets(prob, S, cand)
    n = prob.n
    q_fixed = pack(S, cand)
    model = Model(prob.y, n, prob.absolute, q_fixed, np.arange(3 * n, 3 * n + 3))
    fit = schur_lm(model, cand, T0, w, max_iterations=30, xtol=1e-8)
    cost = np.where(np.isfinite(fit.cost), fit.cost, np.inf)
    best = np.argmin(cost, axis=1)
    ar = np.arange(Bn)
    return fit.theta[ar, best], fit.points[ar, best]


def estimate_home_lean(prob: Problem, stations: np.ndarray, w: np.ndarray,
                       start: np.ndarray | None = None) -> np.ndarray | None:
    """Home point for one layout (n, 3) with the stations held fixed, from ``start`` (3,)
    (default: the station centroid, the first of :func:`home_candidates`), by the lean
    solver.

    The common case of the service's call (nominal layout, no home point): one small
    solve instead of :func:`estimate_home`'s batch of candidates. Returns the home point
    (3,), or None if that solve failed."""
    n = prob.n
    c = stations.mean(axis=0) if start is None else start
    T0 = start_targets(prob, stations, c)
    hp = FastProblem(prob.y, w, n, prob.absolute, _home_cols(n))
    # a start value only: loose tolerances (the cost plateaus within 0.1 %), damped from
    # the first step (the candidate is far from the home point)
    fit = fast_lm(hp, pack(stations, c), T0, max_iterations=30, xtol=1e-6, ftol=1e-3,
                  lam0=1e-2)
    H = fit.q[3 * n:]
    # a start value only: as in estimate_home, the end point counts even if the 30
    # iterations did not reach the (loose) tolerance, as long as the cost went down
    if fit.status < 0 or not (np.all(np.isfinite(H)) and fit.cost <= fit.history[0][1]):
        return None
    return H


@lru_cache(maxsize=64)
def _home_cols(n: int) -> np.ndarray:
    c = np.arange(3 * n, 3 * n + 3)
    c.flags.writeable = False
    return c


def to_frame(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    return (X - t) @ R.T


#: perturbation scales (x the layout's extent) of the later restart rounds
_RESTART_SCALES = (0.05, 0.2, 0.4, 0.7)


def restart_layouts(prob: Problem, S0: np.ndarray | None, H0: np.ndarray | None,
                     opts: SelfCalOptions, rng: np.random.Generator, round_: int = 0
                     ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Alternative start layouts (B, n, 3) in the 321 frame, home starts (B, 3) (NaN =
    estimate with the stations held fixed, several candidates) and labels, for restart
    round ``round_`` (0, 1, ...; a round is only asked for when none before it found a
    plausible solution). The targets are trilaterated from each start.

    With a nominal layout, round 0: its out-of-plane stations mirrored (home kept, or
    estimated), the nominal with the home estimated, and ``multistart`` random
    perturbations (10 % of the extent). Rounds >= 1: ``4 x multistart`` random
    perturbations at 5, 20, 40 and 70 % of the extent; with a given home point, half of
    them keep it (perturbed by half that scale) and mirror the out-of-plane stations at
    random (the relative side of the stations and the home point is what a wrong
    minimum gets wrong), the others estimate it; with more than one out-of-plane station,
    single stations are also mirrored at random.
    Without a nominal: random non-coplanar layouts scaled to the span of the lengths
    (``4 x multistart`` per round).
    """
    n = prob.n
    lays: list[np.ndarray] = []
    homes: list[np.ndarray] = []
    labels: list[str] = []
    nan3 = np.full(3, np.nan)
    if S0 is not None and round_ == 0:
        Sm = S0.copy()
        Sm[:, 2] *= -1
        if H0 is not None:
            lays.append(Sm)
            homes.append(H0)
            labels.append("nominal, stations mirrored in the B1-B2-B3 plane")
            lays.append(S0)
            homes.append(nan3)
            labels.append("nominal, home point estimated")
        lays.append(Sm)
        homes.append(nan3)
        labels.append("nominal, stations mirrored, home point estimated")
        _spread, extent = out_of_plane_spread(S0)
        for k in range(opts.multistart):
            P = S0 + rng.uniform(-0.1, 0.1, S0.shape) * extent
            R, t = frame_321(P)
            lays.append(to_frame(R, t, P))
            homes.append(nan3)
            labels.append(f"random perturbation {k + 1}")
    elif S0 is not None:
        _spread, extent = out_of_plane_spread(S0)
        count = 4 * max(opts.multistart, 1)
        for k in range(count):
            scale = _RESTART_SCALES[k % len(_RESTART_SCALES)]
            P = S0 + rng.uniform(-scale, scale, S0.shape) * extent
            try:
                R, t = frame_321(P)
            except GeometryError:
                continue
            Q = to_frame(R, t, P)
            label = f"round {round_ + 1}, perturbation {k + 1} ({scale:.0%} of the extent)"
            flip = rng.random(n) < 0.5
            flip[:3] = False
            if H0 is not None and (k // len(_RESTART_SCALES)) % 2 == 0:
                if flip[3:].any():
                    Q[flip, 2] *= -1
                    label += ", stations " + ", ".join(str(i + 1) for i in np.flatnonzero(
                        flip)) + " mirrored"
                h = H0 + rng.uniform(-0.5 * scale, 0.5 * scale, 3) * extent
                homes.append(to_frame(R, t, h))  # H0 is in the frame of S0, as P
                label += ", home point perturbed"
            else:
                if n > 4 and flip[3:].any() and not flip[3:].all():
                    Q[flip, 2] *= -1
                    label += ", stations " + ", ".join(str(i + 1) for i in np.flatnonzero(
                        flip)) + " mirrored"
                homes.append(nan3)
                label += ", home point estimated"
            lays.append(Q)
            labels.append(label)
    else:
        yv = np.where(prob.valid[:, :n], prob.y[:, :n], np.nan)
        span = float(np.nanmax(np.nanmax(yv, axis=0) - np.nanmin(yv, axis=0)))
        if prob.absolute:
            span = max(span, float(np.nanmax(np.where(prob.valid[:, n:], prob.y[:, n:],
                                                      np.nan))))
        scale = 1.2 * span
        base = max(opts.multistart, 1) * 4 * round_
        for k in range(max(opts.multistart, 1) * 4):
            P = rng.uniform(-1, 1, (n, 3)) * scale
            try:
                R, t = frame_321(P)
            except GeometryError:
                continue
            Q = to_frame(R, t, P)
            if out_of_plane_spread(Q)[0] < 0.1 * scale:
                continue
            lays.append(Q)
            homes.append(nan3)
            labels.append(f"random layout {base + k + 1}")
    if not lays:
        return np.zeros((0, n, 3)), np.zeros((0, 3)), []
    return np.stack(lays), np.stack(homes), labels


def content_seed(*arrays: object) -> int:
    """A 63-bit seed from the bytes of the given arrays (SHA-256; None, NaN and -0.0
    canonicalised): the same session's data give the same random restarts and Monte
    Carlo draws on every run."""
    h = hashlib.sha256(b"lvmcal.selfcal.v1")
    for a in arrays:
        if a is None:
            h.update(b"|none")
            continue
        x = np.asarray(a, dtype=float)
        x = np.where(np.isnan(x), np.nan, x) + 0.0  # one NaN pattern, -0.0 -> 0.0
        h.update(f"|{x.shape}".encode())
        h.update(np.ascontiguousarray(x, dtype="<f8").tobytes())
    return int.from_bytes(h.digest()[:8], "little") >> 1


def robust_s0(prob: Problem, r: np.ndarray, w: np.ndarray, dof: int) -> np.ndarray:
    """Median-based s0 (..,): median |v| sqrt(w) / (0.6745 sqrt(mean redundancy))."""
    use = (w > 0)
    z = np.where(use, np.abs(r) * np.sqrt(w), np.nan)
    nobs = use.sum(axis=(-2, -1))
    mean_r = max(dof, 1) / np.maximum(nobs, 1)
    med = np.nanmedian(z.reshape(*z.shape[:-2], -1), axis=-1)
    return med / (0.6745 * np.sqrt(mean_r))


def assess(prob: Problem, fit: SchurLMResult, w: np.ndarray, m: int, label: str,
            limit: float) -> tuple[bool, dict[str, Any]]:
    """Is a converged solution plausible? A wrong local minimum leaves *most* residuals
    large, so a median-based s0 above ``limit`` flags it (gross errors in a few readings
    do not)."""
    dof = int((w > 0).sum()) - 3 * m - 3 * prob.n + 3
    rs0 = float(robust_s0(prob, fit.r, w, dof))
    s02 = float(fit.cost) / max(dof, 1)
    ok = bool(fit.status > 0) and rs0 <= limit
    return ok, {"start": label, "status": int(fit.status), "iterations": int(fit.iterations),
                "cost": float(fit.cost), "variance_factor": s02, "robust_s0": rs0,
                "accepted": ok}


def assess_fast(prob: Problem, fit: FastFit, w: np.ndarray, m: int, label: str,
                 limit: float) -> tuple[bool, dict[str, Any]]:
    """:func:`assess` for a :class:`FastFit` (the median by partition, no NaN pass)."""
    nobs = int(np.count_nonzero(w))
    dof = nobs - 3 * m - 3 * prob.n + 3
    z = np.abs(fit.r * np.sqrt(w)).reshape(-1) if nobs == w.size else \
        np.abs(fit.r[w > 0]) * np.sqrt(w[w > 0])
    k = z.size // 2
    part = np.partition(z, (k - 1, k) if z.size % 2 == 0 else k)
    med = 0.5 * (part[k - 1] + part[k]) if z.size % 2 == 0 else part[k]
    mean_r = max(dof, 1) / max(nobs, 1)
    rs0 = float(med / (0.6745 * math.sqrt(mean_r)))
    ok = fit.status > 0 and rs0 <= limit
    return ok, {"start": label, "status": int(fit.status), "iterations": int(fit.iterations),
                "cost": float(fit.cost), "variance_factor": float(fit.cost) / max(dof, 1),
                "robust_s0": rs0, "accepted": bool(ok)}

