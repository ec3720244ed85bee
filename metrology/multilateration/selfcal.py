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

The solver is split into private modules, orchestrated by :func:`self_calibrate`:

* :mod:`._inputs` - validation of the tables, the :class:`._problem.Problem` and weights;
* :mod:`._checks` - counting (under-determined) and geometry (coplanar, singular,
  ill-conditioned) checks;
* :mod:`._start` - start targets, home point estimation, multi-start layouts and the
  wrong-minimum test;
* :mod:`._solve` - Levenberg-Marquardt solves in the 321 parameterisation;
* :mod:`._stats` - residual statistics (redundancy numbers, w-tests) at a solution;
* :mod:`._rejection` - Huber IRLS, data snooping and re-admission of rejected readings;
* :mod:`._datum` - the solution expressed in the requested datum;
* :mod:`._montecarlo` - GUM S1 Monte Carlo.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from metrology._json import jsonable
from metrology.adjustment.coverage import coverage_dof, coverage_summary
from metrology.adjustment.schur import TERMINATION, SchurLMResult
from metrology.adjustment.statistics import GlobalTest, baarda_critical, global_test
from metrology.errors import ConvergenceError, DataError, GeometryError
from metrology.multilateration._checks import (
    check_final_condition,
    check_nominal,
    check_start_condition,
    raise_if_degenerate,
    raise_if_singular_start,
)
from metrology.multilateration._datum import express_in_datum
from metrology.multilateration._fast import FastFit, FastProblem, fast_lm
from metrology.multilateration._inputs import build_problem
from metrology.multilateration._montecarlo import monte_carlo
from metrology.multilateration._problem import Problem, cached_parameter_names
from metrology.multilateration._rejection import (
    Adjustment,
    data_snooping,
    readmit_rejected,
    reweight,
)
from metrology.multilateration._solve import q_of, select, solve
from metrology.multilateration._start import (
    HOME_CANDIDATES,
    assess,
    assess_fast,
    estimate_home,
    estimate_home_lean,
    lean_home_starts,
    restart_layouts,
    start_targets,
    to_frame,
)
from metrology.multilateration._stats import Stats
from metrology.multilateration.calibration import (
    MultilaterationCalibration,
    result_coverage_fields,
)
from metrology.multilateration.dop import pdop
from metrology.multilateration.model import frame_321, pack, unpack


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


_DEFAULT_OPTIONS = SelfCalOptions()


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
    #: 95 % coverage of the s0^2-scaled covariances (coverage.coverage_summary: probability,
    #: dof (None = a-priori), method, k_1d, k_2d, k_3d; k^2 = d F(p; d, dof))
    coverage: dict[str, Any] = field(default_factory=lambda: coverage_summary(None))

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
            "global_test": self.global_test.to_dict(),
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
            "coverage": self.coverage,
            "target_covariances": self.target_covariances,
            **result_coverage_fields(self.parameter_names, self.covariance,
                                     self.target_covariances, self.stations.shape[0],
                                     self.coverage),
        })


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
    opts = options or _DEFAULT_OPTIONS
    if opts.datum not in ("321", "free"):
        raise DataError(f"unknown datum {opts.datum!r} (use '321' or 'free')",
                        field="options.datum")
    if opts.robust not in ("none", "huber"):
        raise DataError(f"unknown robust method {opts.robust!r}", field="options.robust")
    prob, w0 = build_problem(lengths, sigma, absolute, absolute_sigma)
    m, n = prob.y.shape[0], prob.n
    rng: np.random.Generator | None = None  # created when first needed (restarts, MC)

    # ------------------------------------------------------------------ start layout
    if nominal is not None:
        nom = check_nominal(nominal, n, opts.coplanar_tolerance)
        R, t = frame_321(nom)
        S0 = to_frame(R, t, nom)
        H0 = None if home is None else to_frame(R, t, np.asarray(home, float).reshape(3))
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
        fprob = FastProblem(prob.y, w0, n, prob.absolute, prob.cols)

        def check_start(N: np.ndarray, regular: np.ndarray) -> None:
            raise_if_singular_start(N, regular, opts)

        good = False
        if H0 is None:
            # common case first: the home point from the centroid start (stations fixed)
            # and the targets trilaterated from it; if that start ends in a wrong minimum,
            # the same from the other home candidates one by one (~1.5 ms each), and the
            # batched candidates of estimate_home only if none leads to a plausible solution
            for kc, start in enumerate(lean_home_starts(S0)):
                H0l = estimate_home_lean(prob, S0, w0, start)
                if H0l is None:
                    continue
                try:
                    fit = fast = fast_lm(fprob, pack(S0, H0l), start_targets(prob, S0, H0l),
                                         max_iterations=opts.max_iterations,
                                         xtol=opts.tolerance, check_start=check_start)
                except GeometryError:
                    fit = fast = None
                    if kc == 0:
                        break  # singular at the nominal layout: the checked route reports it
                    continue
                good, info = assess_fast(prob, fast, w0, m, "nominal",
                                         opts.wrong_minimum_factor)
                if kc > 0:
                    info["start"] = (f"nominal, home point from candidate {kc + 1} of "
                                     f"{HOME_CANDIDATES}")
                elif not good:
                    info["start"] = "nominal, home point from the station centroid"
                if not good:
                    fit = fast = None
                attempts.append(info)
                if good:
                    break
        if not good:
            if H0 is None:
                H0b, T0b = estimate_home(prob, S0[None], w0)
                H0s, T0 = H0b[0], T0b[0]
            else:
                H0s = H0
                T0 = start_targets(prob, S0, H0)
            fit = fast = fast_lm(fprob, pack(S0, H0s), T0, max_iterations=opts.max_iterations,
                                 xtol=opts.tolerance, check_start=check_start)
            good, info = assess_fast(prob, fast, w0, m, "nominal", opts.wrong_minimum_factor)
            attempts.append(info)
        assert fast is not None
        best_q, best_T = fast.q, fast.T
        need_restart = not good
    else:
        need_restart = True
    if need_restart:
        fast = None
        rng = np.random.default_rng(opts.seed)
        starts = restart_layouts(prob, S0, H0, opts, rng)
        H0b, T0b = estimate_home(prob, starts[0], w0)
        if starts[1] is not None:
            given = np.isfinite(starts[1]).all(-1)
            H0b = np.where(given[:, None], starts[1], H0b)
            T0b = np.where(given[:, None, None], start_targets(prob, starts[0], H0b), T0b)
        fitb = solve(prob, w0, starts[0], H0b, T0b, opts)
        infos = [assess(prob, select(fitb, k), w0, m, starts[2][k], opts.wrong_minimum_factor)
                 for k in range(starts[0].shape[0])]
        attempts.extend(i for _g, i in infos)
        costs = np.where(np.isfinite(fitb.cost), fitb.cost, np.inf)
        kb = int(np.argmin(costs))
        if np.isfinite(costs[kb]) and (best_q is None or fit is None
                                       or not costs[kb] >= fit.cost):
            diag = (q_of(prob, select(fitb, kb)), fitb.points[kb])
        cand = [k for k, (_g, _i) in enumerate(infos) if fitb.status[k] > 0]
        if cand:
            k = min(cand, key=lambda k: fitb.cost[k])
            if fit is None or not fit.status > 0 or fitb.cost[k] < fit.cost * (1 - 1e-9):
                fit = select(fitb, k)
                best_q, best_T = q_of(prob, fit), fit.points
        if fit is None:
            if diag is not None:
                raise_if_degenerate(prob, w0, *diag, opts,
                                     f"no start value converged ({len(attempts)} attempts)")
            raise ConvergenceError(
                f"no start value converged ({len(attempts)} attempts); give nominal station "
                "positions", field="nominal")
        if S0 is None:
            check_start_condition(prob, w0, *unpack(best_q, n), best_T, opts, at="solution")
    assert fit is not None and best_q is not None and best_T is not None
    if fit.status <= 0:
        # a solve that fails near a degenerate layout is reported as degenerate geometry
        # (judged at the lowest-cost end point of all attempts)
        dq, dT = diag if diag is not None else (best_q, best_T)
        raise_if_degenerate(prob, w0, dq, dT, opts,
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
    crit = baarda_critical(opts.alpha)
    max_rej = opts.max_rejections
    if max_rej is None:
        max_rej = max(1, int(0.1 * prob.valid.sum()))
    if fast is not None and not reflected:
        st = Stats.from_fast(fprob, fast)
        pdop_fast = st.pdop
    else:
        st = Stats.compute(prob, q, T, w_use, active)
        pdop_fast = None
    check_final_condition(prob, w_use, q, T, st, opts,
                          fast.Nred if fast is not None and not reflected else None)
    adj = Adjustment(q=q, T=T, w=w_use, w0=w0, factor=np.ones_like(w0), active=active, st=st,
                     history=history, iterations=iterations, status=status, pdop=pdop_fast)
    if opts.robust == "huber":
        reweight(prob, adj, opts)
    if opts.reject_outliers:
        data_snooping(prob, adj, opts, crit, max_rej)
        # re-admission: a reading rejected while other gross errors were still present is
        # re-tested against the final solution and put back if it fits (|w| <= critical)
        if adj.rejected:
            readmit_rejected(prob, adj, opts, crit)

    # ------------------------------------------------------------------ datum and output
    return _finalise(prob, adj, opts, R, t, nominal, attempts, reflected, crit, rng)


def _reflect(q: np.ndarray, targets: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The mirror image z -> -z of stations, home point and targets (exact)."""
    S, H = unpack(q, n)
    S = S.copy()
    H = H.copy()
    S[..., 2] *= -1
    H[..., 2] *= -1
    T = targets.copy()
    T[..., 2] *= -1
    return pack(S, H), T


def _finalise(prob: Problem, adj: Adjustment, opts: SelfCalOptions, R: np.ndarray,
              t: np.ndarray, nominal: np.ndarray | None, attempts: list[dict[str, Any]],
              reflected: bool, crit: float, rng: np.random.Generator | None
              ) -> SelfCalResult:
    """The :class:`SelfCalResult` of the final adjustment ``adj`` (datum, statistics,
    Monte Carlo, message)."""
    q, T, w, factor, active, st = adj.q, adj.T, adj.w, adj.factor, adj.active, adj.st
    rejected, history, pdop_values = adj.rejected, adj.history, adj.pdop
    iterations, status = adj.iterations, adj.status
    n = prob.n
    m = T.shape[0]
    gt = global_test(st.vtpv, st.dof, opts.global_alpha)
    s02 = gt.variance_factor if st.dof > 0 else float("nan")
    scale = s02 if np.isfinite(s02) else 1.0
    all_active = bool(active.all())
    out = express_in_datum(prob, q, T, w, active, st, opts.datum, R, t, nominal, reflected)
    qo, To, Qss, Qtt_a, pcols, datum = out.q, out.T, out.Qss, out.Qtt, out.pcols, out.datum
    S_out, H_out = unpack(qo, n)
    dv = H_out - S_out
    dead = np.sqrt(np.einsum("ni,ni->n", dv, dv))
    if all_active:
        Qtt = Qtt_a
    else:
        Qtt = np.full((m, 3, 3), np.nan)
        Qtt[active] = Qtt_a
    names = cached_parameter_names(n, opts.datum)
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
        mc = monte_carlo(prob, q, T, w, active, opts, rng, Qss, nominal, pcols, st.cov_a)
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
        options=opts, coverage=coverage_summary(coverage_dof(s02, st.dof)))


def with_options(options: SelfCalOptions, **changes: Any) -> SelfCalOptions:
    """Copy of ``options`` with ``changes`` (convenience for callers)."""
    return replace(options, **changes)
