"""Self-calibration of a multilateration network from relative interferometer lengths.

Model (mm): l_ij = |P_j - B_i| - |P_0 - B_i| + e_ij, e_ij ~ N(0, sigma_ij^2), optional
absolute distances a_ij = |P_j - B_i| + e'_ij.  Unknowns: the system parameters (stations
and home point, in the chosen datum) and the m targets.  Solved by Levenberg-Marquardt
with the 3x3 target blocks eliminated (Schur complement,
:mod:`metrology.adjustment.schur`): cost and memory linear in m.

Handedness: relative (and absolute) lengths are invariant under a reflection, so the data
cannot tell a layout from its mirror image.  In the 321 frame the mirror flips the sign of
every z; the sign of the out-of-plane station with the largest |z| is taken from the nominal
layout (or ``SelfCalOptions.out_of_plane_sign``, default -1 as in the paper: B4 below the
plane of B1, B2, B3) and the solution is reflected if needed (an exact operation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any, Literal

import numpy as np
from scipy.linalg import lapack

from metrology.adjustment.robust import huber_weights
from metrology.adjustment.schur import (
    TERMINATION,
    SchurCovariance,
    SchurLMResult,
    condition_number,
    hat_diagonal,
    normal_blocks,
    reduce_normal,
    schur_covariance,
    schur_lm,
)
from metrology.adjustment.statistics import (
    GlobalTest,
    baarda_critical,
    global_test,
    redundancy_numbers,
    standardised_residuals,
)
from metrology.errors import ConvergenceError, DataError, GeometryError
from metrology.multilateration._fast import (
    FastFit,
    FastProblem,
    fast_lm,
    fast_statistics,
    frozen_newton,
)
from metrology.multilateration._serial import jsonable
from metrology.multilateration.calibration import MultilaterationCalibration
from metrology.multilateration.dop import pdop
from metrology.multilateration.model import (
    Model,
    frame_321,
    free_columns,
    inner_constraints,
    linear_trilateration,
    out_of_plane_spread,
    pack,
    parameter_names,
    rigid_fit,
    unpack,
)

_dposv = lapack.dposv


@dataclass(frozen=True)
class SelfCalOptions:
    """Settings of :func:`self_calibrate`.

    datum : "321" (B1 = 0, B2 on +x, B3 in xy) or "free" (inner constraints, minimum trace
        over the stations; coordinates rigidly best-fitted to the nominal layout if given).
    max_iterations, tolerance : LM limits; convergence when the largest step is below
        ``tolerance * (tolerance + max |unknown|)`` (relative, so ~3e-7 mm at 3 m).
    robust : "huber" re-weights by IRLS with Huber's function on Baarda's w (``huber_k``).
    reject_outliers : iterative data snooping at level ``alpha`` (largest |w| above the
        critical value is removed, then re-solve), at most ``max_rejections`` times.
    global_alpha : level of the two-sided chi-square test of the variance factor.
    monte_carlo_trials : > 0 re-solves that many noisy copies of the data (GUM S1), batched.
    seed : random seed for Monte Carlo and random restarts.
    multistart : number of random restarts tried (batched) when the first solution is a
        wrong local minimum, or when no nominal layout is given.
    wrong_minimum_factor : a converged solution whose robust s0 (median-based) exceeds this
        is treated as a wrong local minimum and restarted.
    out_of_plane_sign : -1 / +1 fixes the handedness (sign of z of the station farthest from
        the B1-B2-B3 plane, 321 frame); None takes it from the nominal layout (else -1).
    coplanar_tolerance : stations whose out-of-plane spread is below this fraction of the
        layout's extent are rejected as coplanar.
    max_condition : Jacobi-scaled condition number of the reduced normal matrix at the
        start above which the geometry is rejected.
    """

    datum: Literal["321", "free"] = "321"
    max_iterations: int = 100
    tolerance: float = 1e-10
    robust: Literal["none", "huber"] = "none"
    huber_k: float = 1.5
    reject_outliers: bool = False
    alpha: float = 0.001
    global_alpha: float = 0.05
    monte_carlo_trials: int = 0
    seed: int | None = None
    multistart: int = 8
    max_rejections: int | None = None
    wrong_minimum_factor: float = 5.0
    out_of_plane_sign: int | None = None
    coplanar_tolerance: float = 1e-4
    max_condition: float = 1e12


@dataclass(frozen=True, eq=False)
class SelfCalResult:
    """Outcome of :func:`self_calibrate` (lengths mm, covariances mm^2).

    Arrays over targets have m rows in input order; a rejected (dropped) target has NaN
    coordinates.  Indices in ``rejected`` and ``attempts`` are 0-based array positions
    (target = row, station = column).

    covariance : (p, p) s0^2-scaled covariance of ``parameters``; ``covariance_apriori`` is
        the cofactor matrix (J^T W J)^-1 (sigma0 = 1), i.e. what the a-priori sigmas alone
        predict.  target_covariances (m, 3, 3) are s0^2-scaled likewise.
    residuals : (m, n) v = observed - computed relative lengths (NaN where absent/rejected);
        ``absolute_residuals`` likewise for ADM distances (None without them).
    redundancy : (m, n) redundancy numbers r = 1 - h (diag of I - J Q J^T W).
    standardised_residuals : (m, n) Baarda's w = v / (sigma sqrt(r)) with a-priori sigma.
    snooping : (m, n) bool, |w| > critical_value (data snooping at ``alpha``).
    status : LM status (see metrology.adjustment.schur.TERMINATION), > 0 converged.
    """

    stations: np.ndarray
    home: np.ndarray
    dead_paths: np.ndarray
    targets: np.ndarray
    target_covariances: np.ndarray
    parameter_names: tuple[str, ...]
    parameters: np.ndarray
    covariance: np.ndarray
    covariance_apriori: np.ndarray
    variance_factor: float
    dof: int
    global_test: GlobalTest
    residuals: np.ndarray
    absolute_residuals: np.ndarray | None
    redundancy: np.ndarray
    standardised_residuals: np.ndarray
    snooping: np.ndarray
    alpha: float
    critical_value: float
    rejected: tuple[dict[str, Any], ...]
    iterations: int
    status: int
    termination: str
    message: str
    history: tuple[tuple[int, float, float], ...]
    attempts: tuple[dict[str, Any], ...]
    datum: dict[str, Any]
    n_observations: int
    target_pdop: np.ndarray
    weights_factor: np.ndarray | None = None
    monte_carlo: dict[str, Any] | None = None
    options: SelfCalOptions = field(default_factory=SelfCalOptions)

    @property
    def converged(self) -> bool:
        return self.status > 0

    @property
    def parameter_sigmas(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))

    @property
    def target_sigmas(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diagonal(self.target_covariances, axis1=1, axis2=2), 0, None))

    @property
    def max_standardised_residual(self) -> float:
        w = np.abs(self.standardised_residuals)
        return float(np.nanmax(w)) if np.isfinite(w).any() else float("nan")

    @property
    def calibration(self) -> MultilaterationCalibration:
        """The calibration version (what trilateration needs)."""
        return MultilaterationCalibration(
            stations=self.stations.copy(), home=self.home.copy(),
            dead_paths=self.dead_paths.copy(), parameter_names=self.parameter_names,
            covariance=self.covariance.copy(), datum=dict(self.datum),
            variance_factor=float(self.variance_factor), dof=int(self.dof))

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (NaN -> None)."""
        gt = self.global_test
        mc = self.monte_carlo
        return jsonable({
            "status": self.status,
            "converged": self.converged,
            "message": self.message,
            "termination": self.termination,
            "iterations": self.iterations,
            "datum": self.datum,
            "stations": self.stations,
            "home": self.home,
            "dead_paths": self.dead_paths,
            "targets": self.targets,
            "target_sigmas": self.target_sigmas,
            "parameter_names": list(self.parameter_names),
            "parameters": self.parameters,
            "parameter_sigmas": self.parameter_sigmas,
            "covariance": self.covariance,
            "covariance_apriori": self.covariance_apriori,
            "variance_factor": self.variance_factor,
            "dof": self.dof,
            "global_test": {"variance_factor": gt.variance_factor, "dof": gt.dof,
                            "statistic": gt.statistic, "lower": gt.lower, "upper": gt.upper,
                            "alpha": gt.alpha, "passed": gt.passed},
            "residuals": self.residuals,
            "absolute_residuals": self.absolute_residuals,
            "standardised_residuals": self.standardised_residuals,
            "redundancy": self.redundancy,
            "snooping": self.snooping,
            "alpha": self.alpha,
            "critical_value": self.critical_value,
            "max_standardised_residual": self.max_standardised_residual,
            "rejected": list(self.rejected),
            "attempts": list(self.attempts),
            "convergence": [{"iteration": i, "cost": c, "step_norm": s}
                            for i, c, s in self.history],
            "monte_carlo": mc,
            "pdop": self.target_pdop,
            "n_observations": self.n_observations,
        })


# =========================================================================== input handling
def _as_table(x: Any, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    try:
        a = np.array(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{name} must be a numeric (m, n) array: {exc}", field=name) from exc
    if a.ndim != 2:
        raise DataError(f"{name} must be 2-D (targets x stations), got shape {a.shape}",
                        field=name, reason="bad_shape")
    if shape is not None and a.shape != shape:
        raise DataError(f"{name} has shape {a.shape}, expected {shape}", field=name,
                        reason="bad_shape")
    if np.isinf(a).any():
        raise DataError(f"{name} contains infinite values (use NaN for a missing reading)",
                        field=name, reason="non_finite")
    return a


def _sigma_table(sigma: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    s = np.asarray(sigma, dtype=float)
    n = shape[1]
    if s.ndim == 0:
        v = float(s)
        if not (math.isfinite(v) and v > 0):
            raise DataError(f"{name} must be positive and finite", field=name,
                            reason="bad_sigma")
        return np.full(shape, v)
    elif s.shape == (n,):
        s = np.broadcast_to(s, shape).copy()
    elif s.shape != shape:
        raise DataError(f"{name} must be a scalar, (n,) per station or (m, n), got {s.shape}",
                        field=name, reason="bad_shape")
    if not np.all(np.isfinite(s) & (s > 0)):
        raise DataError(f"{name} must be positive and finite", field=name, reason="bad_sigma")
    return s


def _min_targets(n: int) -> int:
    return math.ceil((3 * n - 3) / (n - 3))


def _check_counts(valid: np.ndarray, n: int, active: np.ndarray, n_slots: int) -> None:
    m_act = int(active.sum())
    n_obs = int(valid[active].sum())
    unknowns = 3 * m_act + 3 * n - 3
    if n_obs < unknowns:
        missing = int(active.sum() * n_slots - n_obs)
        extra = f" ({missing} readings missing)" if missing else ""
        raise DataError(
            f"under-determined: {n_obs} readings{extra} for {unknowns} unknowns "
            f"(3 x {m_act} targets + {3 * n - 3} system parameters); {n} stations need at "
            f"least {_min_targets(n)} targets with complete readings, got {m_act}",
            field="lengths", reason="under_determined")


# =========================================================================== solve helpers
@dataclass
class _Problem:
    y: np.ndarray  # (m, K)
    sig: np.ndarray  # (m, K) a-priori sigma (NaN where absent)
    valid: np.ndarray  # (m, K)
    n: int
    absolute: bool
    cols: np.ndarray  # 321 columns
    all_valid: bool = False  # every slot has a reading

    @property
    def K(self) -> int:
        return self.y.shape[1]


def _ranges(prob: _Problem, stations: np.ndarray, home: np.ndarray, y: np.ndarray | None = None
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


def _home_candidates(stations: np.ndarray) -> np.ndarray:
    """Start values for the home point when none is given: (..., H, 3)."""
    c = stations.mean(axis=-2)
    X = stations - c[..., None, :]
    _u, s, vt = np.linalg.svd(X, full_matrices=False)
    ext = np.sqrt((s ** 2).sum(-1) / stations.shape[-2])[..., None]
    cands = [c]
    for k in range(3):
        for f in (-0.5, 0.5):
            cands.append(c + f * ext * vt[..., k, :])
    return np.stack(cands, axis=-2)


def _start_targets(prob: _Problem, stations: np.ndarray, home: np.ndarray) -> np.ndarray:
    if stations.ndim == 2 and prob.all_valid:
        T = _start_targets_complete(prob, stations, home)
        if T is not None:
            return T
    rng = _ranges(prob, stations, home)
    return linear_trilateration(stations, rng, home[..., None, :])


def _start_targets_complete(prob: _Problem, stations: np.ndarray, home: np.ndarray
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
    rng = prob.y[:, n:] if prob.absolute else prob.y + rho0
    rhs = rng * rng - np.einsum("ni,ni->n", Bc, Bc)
    N = A.T @ A
    # the general routine's regularity test (det of the trace-scaled matrix)
    if not abs(np.linalg.det(N / np.trace(N))) > 1e-14:
        return None
    _c, x, info = _dposv(N, A.T @ rhs.T)
    if info != 0:
        return None
    return x[:3].T + c


def _estimate_home(prob: _Problem, stations: np.ndarray, w: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Home point and targets with the stations held fixed, batched over starts.

    stations (B, n, 3). Tries the candidates of :func:`_home_candidates` at once and keeps
    the cheapest per start. Returns (home (B, 3), targets (B, m, 3)).
    """
    Bn = stations.shape[0]
    cand = _home_candidates(stations)  # (B, H, 3)
    H = cand.shape[1]
    S = np.repeat(stations[:, None], H, axis=1)  # (B, H, n, 3)
    T0 = _start_targets(prob, S, cand)
    n = prob.n
    q_fixed = pack(S, cand)
    model = Model(prob.y, n, prob.absolute, q_fixed, np.arange(3 * n, 3 * n + 3))
    fit = schur_lm(model, cand, T0, w, max_iterations=30, xtol=1e-8)
    cost = np.where(np.isfinite(fit.cost), fit.cost, np.inf)
    best = np.argmin(cost, axis=1)
    ar = np.arange(Bn)
    return fit.theta[ar, best], fit.points[ar, best]


def _solve(prob: _Problem, w: np.ndarray, stations: np.ndarray, home: np.ndarray,
           targets: np.ndarray, opts: SelfCalOptions, max_iterations: int | None = None
           ) -> SchurLMResult:
    """LM in the 321 parameterisation from (batched) start values."""
    q = pack(stations, home)
    model = Model(prob.y, prob.n, prob.absolute, np.zeros(3 * prob.n + 3), prob.cols)
    return schur_lm(model, q[..., prob.cols], targets, w,
                    max_iterations=max_iterations or opts.max_iterations, xtol=opts.tolerance)


def _robust_s0(prob: _Problem, r: np.ndarray, w: np.ndarray, dof: int) -> np.ndarray:
    """Median-based s0 (..,): median |v| sqrt(w) / (0.6745 sqrt(mean redundancy))."""
    use = (w > 0)
    z = np.where(use, np.abs(r) * np.sqrt(w), np.nan)
    nobs = use.sum(axis=(-2, -1))
    mean_r = max(dof, 1) / np.maximum(nobs, 1)
    med = np.nanmedian(z.reshape(*z.shape[:-2], -1), axis=-1)
    return med / (0.6745 * np.sqrt(mean_r))


def _to_frame(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    return (X - t) @ R.T


def _reflect(q: np.ndarray, targets: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    S, H = unpack(q, n)
    S = S.copy()
    H = H.copy()
    S[..., 2] *= -1
    H[..., 2] *= -1
    T = targets.copy()
    T[..., 2] *= -1
    return pack(S, H), T


# =========================================================================== main entry
def self_calibrate(lengths: np.ndarray, sigma: float | np.ndarray, *,
                   absolute: np.ndarray | None = None,
                   absolute_sigma: float | np.ndarray | None = None,
                   nominal: np.ndarray | None = None, home: np.ndarray | None = None,
                   options: SelfCalOptions | None = None) -> SelfCalResult:
    """Self-calibrate a multilateration network (stations, home point, targets).

    Parameters
    ----------
    lengths : (m, n) relative lengths l_ij = |P_j - B_i| - |P_0 - B_i| in mm; row j-1 is
        target j, column i-1 station i; NaN = missing reading.
    sigma : a-priori standard deviation of a length reading, mm: scalar, (n,) per station
        or (m, n).
    absolute : optional (m, n) absolute (ADM) distances |P_j - B_i|, NaN where absent;
        ``absolute_sigma`` their sigma (default ``sigma``).
    nominal : optional (n, 3) nominal / start station coordinates in any frame (mm); they
        are transformed into the datum. Without them an automatic multi-start is used.
    home : optional (3,) start value of the home point in the frame of ``nominal``
        (default: estimated with the start stations held fixed).
    options : :class:`SelfCalOptions`.

    Returns
    -------
    SelfCalResult

    Raises
    ------
    DataError : bad shapes, non-positive sigma, too few readings (under-determined).
    GeometryError : fewer than 4 stations, coplanar / collinear stations, singular normal
        matrix at the start values.
    ConvergenceError : no start value led to a converged solution.
    """
    opts = options or SelfCalOptions()
    if opts.datum not in ("321", "free"):
        raise DataError(f"unknown datum {opts.datum!r} (use '321' or 'free')",
                        field="options.datum")
    if opts.robust not in ("none", "huber"):
        raise DataError(f"unknown robust method {opts.robust!r}", field="options.robust")
    L = _as_table(lengths, "lengths")
    m, n = L.shape
    if n < 4:
        raise GeometryError(f"self-calibration needs at least 4 stations, got {n}",
                            field="lengths", reason="too_few_stations")
    sig = _sigma_table(sigma, (m, n), "sigma")
    has_abs = absolute is not None
    if has_abs:
        A = _as_table(absolute, "absolute", (m, n))
        sig_a = _sigma_table(sigma if absolute_sigma is None else absolute_sigma, (m, n),
                             "absolute_sigma")
        y = np.concatenate([L, A], axis=1)
        sg = np.concatenate([sig, sig_a], axis=1)
    else:
        y, sg = L, sig
    valid = np.isfinite(y)
    all_valid = bool(valid.all())
    if not all_valid:
        per_target = valid.sum(axis=1)
        few = np.flatnonzero(per_target < 3)
        if few.size:
            raise DataError(
                f"target(s) {', '.join(str(j + 1) for j in few[:10])} have fewer than 3 "
                "readings (a target needs >= 3 to be located)", field="lengths",
                reason="too_few_readings")
        _check_counts(valid, n, np.ones(m, bool), y.shape[1])
        sg = np.where(valid, sg, np.nan)
        w0 = np.where(valid, 1.0 / np.where(valid, sg, 1.0) ** 2, 0.0)
    else:
        if m * y.shape[1] < 3 * m + 3 * n - 3:
            _check_counts(valid, n, np.ones(m, bool), y.shape[1])
        w0 = 1.0 / (sg * sg)
    prob = _Problem(y, sg, valid, n, has_abs, _cols321(n), all_valid)
    rng: np.random.Generator | None = None  # created when first needed (restarts, MC)

    # ------------------------------------------------------------------ start layout
    if nominal is not None:
        nom = np.asarray(nominal, float)
        if nom.shape != (n, 3) or not np.all(np.isfinite(nom)):
            raise DataError(f"nominal must be a finite ({n}, 3) array, got shape {nom.shape}",
                            field="nominal", reason="bad_shape")
        spread, extent = out_of_plane_spread(nom)
        if spread <= opts.coplanar_tolerance * extent:
            raise GeometryError(
                f"stations are coplanar (out-of-plane spread {spread:.3g} mm over an extent "
                f"of {extent:.4g} mm): a self-calibration needs non-coplanar stations",
                field="nominal", reason="coplanar_stations")
        R, t = frame_321(nom)
        S0 = _to_frame(R, t, nom)
        H0 = None if home is None else _to_frame(R, t, np.asarray(home, float).reshape(3))
        ref_station = 3 + int(np.argmax(np.abs(S0[3:, 2])))
        sign = opts.out_of_plane_sign or (1 if S0[ref_station, 2] > 0 else -1)
    else:
        R, t = np.eye(3), np.zeros(3)
        S0, H0 = None, None
        ref_station = None
        sign = opts.out_of_plane_sign or -1

    attempts: list[dict[str, Any]] = []
    fit: SchurLMResult | FastFit | None = None
    best_q = best_T = None
    fast: FastFit | None = None  # the lean solver's result, with its Schur factors
    fprob: FastProblem | None = None
    diag: tuple[np.ndarray, np.ndarray] | None = None  # lowest-cost end point (diagnosis)
    if S0 is not None:
        if H0 is None:
            H0b, T0b = _estimate_home(prob, S0[None], w0)
            H0s, T0 = H0b[0], T0b[0]
        else:
            H0s = H0
            T0 = _start_targets(prob, S0, H0)
        fprob = FastProblem(y, w0, n, has_abs, prob.cols)

        def check_start(N: np.ndarray, regular: np.ndarray) -> None:
            _raise_if_singular_start(N, regular, opts)

        fit = fast = fast_lm(fprob, pack(S0, H0s), T0, max_iterations=opts.max_iterations,
                             xtol=opts.tolerance, check_start=check_start)
        good, info = _assess_fast(prob, fast, w0, m, "nominal", opts.wrong_minimum_factor)
        attempts.append(info)
        best_q, best_T = fast.q, fast.T
        need_restart = not good
    else:
        need_restart = True
    if need_restart:
        fast = None
        rng = np.random.default_rng(opts.seed)
        starts = _restart_layouts(prob, S0, H0, opts, rng)
        H0b, T0b = _estimate_home(prob, starts[0], w0)
        if starts[1] is not None:
            given = np.isfinite(starts[1]).all(-1)
            H0b = np.where(given[:, None], starts[1], H0b)
            T0b = np.where(given[:, None, None], _start_targets(prob, starts[0], H0b), T0b)
        fitb = _solve(prob, w0, starts[0], H0b, T0b, opts)
        infos = [_assess(prob, _select(fitb, k), w0, m, starts[2][k], opts.wrong_minimum_factor)
                 for k in range(starts[0].shape[0])]
        attempts.extend(i for _g, i in infos)
        costs = np.where(np.isfinite(fitb.cost), fitb.cost, np.inf)
        kb = int(np.argmin(costs))
        if np.isfinite(costs[kb]) and (best_q is None or fit is None
                                       or not costs[kb] >= fit.cost):
            diag = (_q_of(prob, _select(fitb, kb)), fitb.points[kb])
        cand = [k for k, (_g, _i) in enumerate(infos) if fitb.status[k] > 0]
        if cand:
            k = min(cand, key=lambda k: fitb.cost[k])
            if fit is None or not fit.status > 0 or fitb.cost[k] < fit.cost * (1 - 1e-9):
                fit = _select(fitb, k)
                best_q, best_T = _q_of(prob, fit), fit.points
        if fit is None:
            if diag is not None:
                _raise_if_degenerate(prob, w0, *diag, opts,
                                     f"no start value converged ({len(attempts)} attempts)")
            raise ConvergenceError(
                f"no start value converged ({len(attempts)} attempts); give nominal station "
                "positions", field="nominal")
        if S0 is None:
            _check_start_condition(prob, w0, *unpack(best_q, n), best_T, opts, at="solution")
    assert fit is not None and best_q is not None and best_T is not None
    if fit.status <= 0:
        # a solve that fails near a degenerate layout is reported as degenerate geometry
        # (judged at the lowest-cost end point of all attempts)
        dq, dT = diag if diag is not None else (best_q, best_T)
        _raise_if_degenerate(prob, w0, dq, dT, opts,
                             f"the solve did not converge ({TERMINATION[int(fit.status)]} "
                             f"after {int(fit.iterations)} iterations)")
        raise ConvergenceError(
            f"self-calibration did not converge: {TERMINATION[int(fit.status)]} after "
            f"{int(fit.iterations)} iterations", field="lengths")

    # ------------------------------------------------------------------ handedness
    q, T = best_q, best_T
    S, _H = unpack(q, n)
    rs = ref_station if ref_station is not None else 3 + int(np.argmax(np.abs(S[3:, 2])))
    reflected = bool(np.sign(S[rs, 2]) != sign and S[rs, 2] != 0)
    if reflected:
        q, T = _reflect(q, T, n)
    history = list(fit.history)
    iterations = int(fit.iterations)
    status = int(fit.status)

    # ------------------------------------------------------------------ robust / snooping
    active = np.ones(m, bool)
    w_use = w0.copy()
    factor = np.ones_like(w0)
    rejected: list[dict[str, Any]] = []
    crit = baarda_critical(opts.alpha)
    max_rej = opts.max_rejections
    if max_rej is None:
        max_rej = max(1, int(0.1 * valid.sum()))
    if fast is not None and not reflected:
        st = _Stats.from_fast(fprob, fast)
        pdop_fast = st.pdop
    else:
        st = _Stats.compute(prob, q, T, w_use, active)
        pdop_fast = None
    _check_final_condition(prob, w_use, q, T, st, opts,
                           fast.Nred if fast is not None and not reflected else None)
    if opts.robust == "huber":
        pdop_fast = None
        q, T, factor, st, extra = _irls(prob, q, T, w0, active, opts, st)
        w_use = w0 * factor
        iterations += extra
    while opts.reject_outliers and len(rejected) < max_rej:
        wabs = np.where(w_use > 0, np.abs(st.w_test), np.nan)
        if not np.isfinite(wabs).any():
            break
        j, k = np.unravel_index(int(np.nanargmax(wabs)), wabs.shape)
        wmax = float(wabs[j, k])
        if wmax <= crit:
            break
        n_valid_j = int((w_use[j] > 0).sum())
        w_try = w_use.copy()
        act_try = active.copy()
        if n_valid_j - 3 <= 1:
            entry = {"target": int(j), "station": None, "w": float(st.w_test[j, k]),
                     "value": None, "kind": "target",
                     "reason": f"target has local redundancy {n_valid_j - 3}: the gross error "
                               "cannot be attributed to one reading, the whole target is "
                               "dropped", "max_station": int(k % n)}
            w_try[j] = 0.0
            act_try[j] = False
        else:
            k, alternatives = _pick_in_target(prob, q, T, w_use, active, st, j, k, opts)
            entry = {"target": int(j), "station": int(k % n), "w": float(st.w_test[j, k]),
                     "value": float(y[j, k]), "kind": "absolute" if k >= n else "relative",
                     "residual": float(st.r[j, k])}
            if alternatives:
                entry["alternatives"] = alternatives
            w_try[j, k] = 0.0
        try:
            _check_counts(w_try > 0, n, act_try, y.shape[1])
        except DataError:
            break  # rejecting more would make the network under-determined
        w_use, active = w_try, act_try
        w0 = np.where(w_try > 0, w0, 0.0)
        rejected.append(entry)
        pdop_fast = None
        fit2 = _solve_active(prob, w_use, q, T, active, opts)
        history.extend((iterations + i, c, s) for i, c, s in fit2.history[1:])
        iterations += int(fit2.iterations)
        status = int(fit2.status)
        q, T = _scatter(prob, fit2, q, T, active)
        if opts.robust == "huber":
            st = _Stats.compute(prob, q, T, w_use, active)
            q, T, factor, st, extra = _irls(prob, q, T, w0, active, opts, st)
            w_use = w0 * factor
            iterations += extra
        else:
            st = _Stats.compute(prob, q, T, w_use, active)

    # re-admission: a reading rejected while other gross errors were still present is
    # re-tested against the final solution and put back if it fits (|w| <= critical)
    if opts.reject_outliers and rejected:
        for _round in range(len(rejected)):
            back = _readmit(prob, q, T, w_use, active, st, rejected, crit, sg)
            if back is None:
                break
            idx, (j, k) = back
            w_use = w_use.copy()
            w_use[j, k] = 1.0 / sg[j, k] ** 2
            w0 = w0.copy()
            w0[j, k] = w_use[j, k]
            rejected.pop(idx)
            pdop_fast = None
            fit2 = _solve_active(prob, w_use, q, T, active, opts)
            history.extend((iterations + i, c, s_) for i, c, s_ in fit2.history[1:])
            iterations += int(fit2.iterations)
            status = int(fit2.status)
            q, T = _scatter(prob, fit2, q, T, active)
            st = _Stats.compute(prob, q, T, w_use, active)

    # ------------------------------------------------------------------ datum and output
    return _finalise(prob, q, T, w_use, w0, factor, active, st, opts, R, t, nominal,
                     rejected, attempts, history, iterations, status, reflected, crit, rng,
                     pdop_fast)


# =========================================================================== pieces
def _q_of(prob: _Problem, fit: SchurLMResult) -> np.ndarray:
    q = np.zeros((*fit.theta.shape[:-1], 3 * prob.n + 3))
    q[..., prob.cols] = fit.theta
    return q


def _select(fit: SchurLMResult, k: int) -> SchurLMResult:
    return SchurLMResult(fit.theta[k], fit.points[k], fit.r[k], fit.Jt[k], fit.Js[k],
                         fit.cost[k], fit.status[k], fit.iterations[k], fit.history)


def _assess(prob: _Problem, fit: SchurLMResult, w: np.ndarray, m: int, label: str,
            limit: float) -> tuple[bool, dict[str, Any]]:
    """Is a converged solution plausible? A wrong local minimum leaves *most* residuals
    large, so a median-based s0 above ``limit`` flags it (gross errors in a few readings
    do not)."""
    dof = int((w > 0).sum()) - 3 * m - 3 * prob.n + 3
    rs0 = float(_robust_s0(prob, fit.r, w, dof))
    s02 = float(fit.cost) / max(dof, 1)
    ok = bool(fit.status > 0) and rs0 <= limit
    return ok, {"start": label, "status": int(fit.status), "iterations": int(fit.iterations),
                "cost": float(fit.cost), "variance_factor": s02, "robust_s0": rs0,
                "accepted": ok}


def _assess_fast(prob: _Problem, fit: FastFit, w: np.ndarray, m: int, label: str,
                 limit: float) -> tuple[bool, dict[str, Any]]:
    """:func:`_assess` for a :class:`FastFit` (the median by partition, no NaN pass)."""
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


def _restart_layouts(prob: _Problem, S0: np.ndarray | None, H0: np.ndarray | None,
                     opts: SelfCalOptions, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray | None, list[str]]:
    """Alternative start layouts (B, n, 3) in the 321 frame, home starts (B, 3) (NaN =
    estimate) and labels.

    With a nominal layout: its out-of-plane stations mirrored (home kept, or estimated),
    the nominal with the home estimated, and random perturbations (10 % of the extent).
    Without one: random non-coplanar layouts scaled to the span of the lengths.
    """
    n = prob.n
    lays: list[np.ndarray] = []
    homes: list[np.ndarray] = []
    labels: list[str] = []
    nan3 = np.full(3, np.nan)
    if S0 is not None:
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
            lays.append(_to_frame(R, t, P))
            homes.append(nan3)
            labels.append(f"random perturbation {k + 1}")
    else:
        yv = np.where(prob.valid[:, :n], prob.y[:, :n], np.nan)
        span = float(np.nanmax(np.nanmax(yv, axis=0) - np.nanmin(yv, axis=0)))
        if prob.absolute:
            span = max(span, float(np.nanmax(np.where(prob.valid[:, n:], prob.y[:, n:],
                                                      np.nan))))
        scale = 1.2 * span
        for k in range(max(opts.multistart, 1) * 4):
            P = rng.uniform(-1, 1, (n, 3)) * scale
            try:
                R, t = frame_321(P)
            except GeometryError:
                continue
            Q = _to_frame(R, t, P)
            if out_of_plane_spread(Q)[0] < 0.1 * scale:
                continue
            lays.append(Q)
            homes.append(nan3)
            labels.append(f"random layout {k + 1}")
    return np.stack(lays), np.stack(homes), labels


def _check_start_condition(prob: _Problem, w: np.ndarray, S: np.ndarray, H: np.ndarray,
                           T: np.ndarray, opts: SelfCalOptions, at: str = "start values"
                           ) -> None:
    model = Model(prob.y, prob.n, prob.absolute, np.zeros(3 * prob.n + 3), prob.cols)
    q = pack(S, H)
    r, Jt, Js = model(q[prob.cols], T)
    Nred, *_ = reduce_normal(normal_blocks(r, w, Jt, Js))
    _raise_if_singular_start(Nred, np.array([np.all(np.isfinite(Nred))]), opts, at)


def _raise_if_singular_start(Nred: np.ndarray, regular: np.ndarray, opts: SelfCalOptions,
                             at: str = "start values") -> None:
    """GeometryError if a target block is singular or the reduced normal matrix is
    ill-conditioned (Jacobi-scaled condition number >= ``opts.max_condition``)."""
    if not (regular.all() and np.all(np.isfinite(Nred))):
        raise GeometryError(f"a target's 3x3 normal block is singular at the {at} "
                            "(its stations are coplanar or it sits on a station)",
                            field="lengths", reason="singular_target")
    cond = condition_number(Nred)
    if not cond < opts.max_condition:
        raise GeometryError(
            f"the normal matrix is singular at the {at} (condition number {cond:.3g} > "
            f"{opts.max_condition:.3g}): the stations are (nearly) coplanar or the targets do "
            "not span the volume", field="nominal", reason="ill_conditioned")


def _check_final_condition(prob: _Problem, w: np.ndarray, q: np.ndarray, T: np.ndarray,
                           st: _Stats, opts: SelfCalOptions, Nred: np.ndarray | None) -> None:
    """A converged solve that ends ill-conditioned is degenerate geometry, too.

    Cheap screen first: with g = max_i N_ii Q_ii (Jacobi-scaled inverse diagonal),
    g <= cond <= p^2 g, so the eigenvalues are computed only when p^2 g reaches the limit.
    """
    Q = st.cov_a.Qss
    p = Q.shape[0]
    if Nred is None:
        try:
            Nred = np.linalg.inv(Q)
        except np.linalg.LinAlgError:
            Nred = np.full_like(Q, np.inf)
    g = float(np.max(np.diagonal(Nred) * np.diagonal(Q)))
    if not p * p * g < opts.max_condition:
        _raise_if_degenerate(prob, w, q, T, opts, "the solve converged to an ill-conditioned "
                             "solution", Nred=Nred if np.all(np.isfinite(Nred)) else None,
                             failed=False)


def _raise_if_degenerate(prob: _Problem, w: np.ndarray, q: np.ndarray, T: np.ndarray,
                         opts: SelfCalOptions, context: str,
                         Nred: np.ndarray | None = None, failed: bool = True) -> None:
    """GeometryError if the estimate (q, T) shows a degenerate network.

    Figures: the out-of-plane spread of the *estimated* stations (max distance from their
    best-fit plane) against their extent, and the Jacobi-scaled condition number of the
    reduced normal matrix there.  'coplanar_stations' when the spread is below 1 % of the
    extent and the solve ``failed`` or the condition number is at least
    ``opts.max_condition`` (or the matrix is singular); 'ill_conditioned' when only the
    condition number is; otherwise nothing is raised (the caller reports its own failure).
    """
    S = unpack(q, prob.n)[0]
    if not (np.all(np.isfinite(S)) and np.all(np.isfinite(T))):
        return
    spread, extent = out_of_plane_spread(S)
    if Nred is None:
        model = Model(prob.y, prob.n, prob.absolute, np.zeros(3 * prob.n + 3), prob.cols)
        r, Jt, Js = model(q[prob.cols], T)
        Nred = reduce_normal(normal_blocks(r, w, Jt, Js))[0]
    cond = condition_number(Nred) if np.all(np.isfinite(Nred)) else float("inf")
    ill = not cond < opts.max_condition
    flat = spread <= 0.01 * extent
    figures = (f"out-of-plane spread {spread:.2g} mm over {extent:.4g} mm; condition number "
               f"of the reduced normal matrix {cond:.2g}")
    if flat and (ill or failed):
        raise GeometryError(
            f"degenerate geometry: the estimated stations are nearly coplanar ({figures}); "
            f"{context}. A self-calibration needs stations well out of one plane "
            "(Takatsuji's restriction)", field="nominal", reason="coplanar_stations")
    if ill:
        raise GeometryError(
            f"degenerate geometry: the normal matrix is ill-conditioned at the estimate "
            f"({figures}; limit {opts.max_condition:.2g}); {context}. The stations are "
            "nearly coplanar or the targets do not span the volume", field="nominal",
            reason="ill_conditioned")


def _pick_in_target(prob: _Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray,
                    active: np.ndarray, st: _Stats, j: int, k: int, opts: SelfCalOptions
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
    sub = _Problem(prob.y[active], prob.sig[active], prob.valid[active], prob.n, prob.absolute,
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


def _readmit(prob: _Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray, active: np.ndarray,
             st: _Stats, rejected: list[dict[str, Any]], crit: float, sg: np.ndarray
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


def _solve_active(prob: _Problem, w: np.ndarray, q: np.ndarray, T: np.ndarray,
                  active: np.ndarray, opts: SelfCalOptions) -> SchurLMResult:
    sub = _Problem(prob.y[active], prob.sig[active], prob.valid[active], prob.n, prob.absolute,
                   prob.cols)
    S, H = unpack(q, prob.n)
    return _solve(sub, w[active], S, H, T[active], opts)


def _scatter(prob: _Problem, fit: SchurLMResult, q: np.ndarray, T: np.ndarray,
             active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q2 = q.copy()
    q2[prob.cols] = fit.theta
    T2 = np.full_like(T, np.nan)
    T2[active] = fit.points
    return q2, T2


@dataclass
class _Stats:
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
    def from_fast(cls, fprob: FastProblem, fit: FastFit) -> _Stats:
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
    def compute(cls, prob: _Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray,
                active: np.ndarray) -> _Stats:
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


def _irls(prob: _Problem, q: np.ndarray, T: np.ndarray, w0: np.ndarray, active: np.ndarray,
          opts: SelfCalOptions, st: _Stats, max_rounds: int = 30
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, _Stats, int]:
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
        fit = _solve_active(prob, w, q, T, active, opts)
        extra += int(fit.iterations)
        q, T = _scatter(prob, fit, q, T, active)
        st = _Stats.compute(prob, q, T, w, active)
        if change < 1e-3:
            break
    return q, T, factor, st, extra


def _finalise(prob: _Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray, w0: np.ndarray,
              factor: np.ndarray, active: np.ndarray, st: _Stats, opts: SelfCalOptions,
              R: np.ndarray, t: np.ndarray, nominal: np.ndarray | None,
              rejected: list[dict[str, Any]], attempts: list[dict[str, Any]],
              history: list[tuple[int, float, float]], iterations: int, status: int,
              reflected: bool, crit: float, rng: np.random.Generator | None,
              pdop_values: np.ndarray | None = None) -> SelfCalResult:
    n = prob.n
    m = T.shape[0]
    gt = global_test(st.vtpv, st.dof, opts.global_alpha)
    s02 = gt.variance_factor if st.dof > 0 else float("nan")
    scale = s02 if np.isfinite(s02) else 1.0
    cols = prob.cols
    all_active = bool(active.all())
    if opts.datum == "321":
        qo, To = q, T
        Qss = st.cov_a.Qss
        Qtt_a = st.cov_a.Qtt
        pcols = cols
        desc = ("321: B1 = (0, 0, 0), B2 on +x (y2 = z2 = 0), B3 in the xy plane (z3 = 0, "
                f"y3 > 0); out-of-plane sign of the layout {'+' if q[3 * 3 + 2] > 0 else '-'}"
                "z for station 4")
        datum = {"type": "321", "description": desc, "fixed": ["x1", "y1", "z1", "y2", "z2",
                                                               "z3"],
                 "reflected": reflected,
                 "from_input_frame": {"rotation": R, "translation": t}}
    else:
        S, H = unpack(q, n)
        if nominal is not None:
            Rf, tf = rigid_fit(S, np.asarray(nominal, float))
            ref = "the nominal layout (least-squares rigid fit)"
        else:
            Rf, tf = np.eye(3), np.zeros(3)
            ref = "the 321 solution frame"
        S2 = S @ Rf.T + tf
        H2 = H @ Rf.T + tf
        To = T @ Rf.T + tf
        qo = pack(S2, H2)
        pcols = np.arange(3 * n + 3)
        model = Model(prob.y[active], n, prob.absolute, np.zeros(3 * n + 3), pcols)
        _r, Jt_f, Js_f = model(qo, To[active])
        covf = schur_covariance(Jt_f, Js_f, w[active], inner_constraints(S2))
        Qss, Qtt_a = covf.Qss, covf.Qtt
        datum = {"type": "free",
                 "description": "free network: 6 inner constraints (minimum trace over the "
                                f"station coordinates, rotations about their centroid); frame "
                                f"of {ref}",
                 "constraints": "sum dB_i = 0, sum (B_i - c) x dB_i = 0",
                 "reflected": reflected}
    datum = jsonable(datum)
    S_out, H_out = unpack(qo, n)
    dv = H_out - S_out
    dead = np.sqrt(np.einsum("ni,ni->n", dv, dv))
    if all_active:
        Qtt = Qtt_a
    else:
        Qtt = np.full((m, 3, 3), np.nan)
        Qtt[active] = Qtt_a
    names = _names(n, opts.datum)
    params = qo[pcols]
    cov = scale * Qss
    used = w > 0
    resid = st.r if used.all() else np.where(used, st.r, np.nan)
    redund = st.redundancy
    wt = st.w_test
    with np.errstate(invalid="ignore"):
        snoop = np.abs(wt) > crit  # False where NaN
    if pdop_values is not None and all_active:
        pd = pdop_values
    else:
        pd = np.full(m, np.nan)
        pd[active] = pdop(T[active], unpack(q, n)[0])
    mc = None
    if opts.monte_carlo_trials > 0:
        if rng is None:
            rng = np.random.default_rng(opts.seed)
        mc = _monte_carlo(prob, q, T, w, active, opts, rng, Qss, nominal, pcols, st.cov_a)
    msg_parts = [f"converged in {iterations} iterations" if status > 0 else
                 f"not converged after {iterations} iterations"]
    if reflected:
        msg_parts.append("solution reflected to the requested handedness")
    if len(attempts) > 1:
        msg_parts.append(f"{len(attempts)} start values tried")
    if rejected:
        msg_parts.append(f"{len(rejected)} gross error(s) removed")
    msg_parts.append(f"global test {'passed' if gt.passed else 'FAILED'} "
                     f"(s0^2 = {s02:.3g}, dof = {st.dof})")
    return SelfCalResult(
        stations=S_out, home=H_out, dead_paths=dead, targets=To,
        target_covariances=scale * Qtt, parameter_names=names, parameters=params,
        covariance=cov, covariance_apriori=Qss, variance_factor=s02, dof=st.dof,
        global_test=gt, residuals=resid[:, :n],
        absolute_residuals=resid[:, n:] if prob.absolute else None,
        redundancy=redund[:, :n], standardised_residuals=wt[:, :n], snooping=snoop[:, :n],
        alpha=opts.alpha, critical_value=crit, rejected=tuple(rejected),
        iterations=iterations, status=status, termination=TERMINATION[status],
        message="; ".join(msg_parts), history=tuple(history), attempts=tuple(attempts),
        datum=datum, n_observations=int(np.count_nonzero(used)), target_pdop=pd,
        weights_factor=factor if opts.robust == "huber" else None, monte_carlo=mc,
        options=opts)


@lru_cache(maxsize=64)
def _names(n: int, datum: str) -> tuple[str, ...]:
    return tuple(parameter_names(n, datum))


@lru_cache(maxsize=64)
def _cols321(n: int) -> np.ndarray:
    c = free_columns(n, "321")
    c.flags.writeable = False
    return c


def _monte_carlo(prob: _Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray,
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


def with_options(options: SelfCalOptions, **changes: Any) -> SelfCalOptions:
    """Copy of ``options`` with ``changes`` (convenience for callers)."""
    return replace(options, **changes)
