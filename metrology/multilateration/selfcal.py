"""Self-calibration of a multilateration network from relative interferometer lengths.

Model (mm): l_ij = |P_j - B_i| - |P_0 - B_i| + e_ij, e_ij ~ N(0, sigma_ij^2), optional
absolute distances a_ij = |P_j - B_i| + e'_ij.  Unknowns: the system parameters (stations
and home point, in the chosen datum) and the m targets.  Solved by Levenberg-Marquardt
with the 3x3 target blocks eliminated (Schur complement,
:mod:`metrology.adjustment.schur`): cost and memory linear in m.

Handedness: relative (and absolute) lengths are invariant under a reflection, so the data
cannot tell a layout from its mirror image.  In the 321 frame the mirror flips the sign of
every z.  The nominal layout decides through all of its out-of-plane evidence - every
station off the B1-B2-B3 plane and the home point when one is given, each weighed by its
distance from the plane against the nominal's uncertainty (``SelfCalOptions.nominal_sigma``;
:mod:`._handedness`) - and the solution is reflected if needed (an exact operation).
Evidence below ``handedness_min_evidence`` is reported as undecided (flag
"handedness_undecided"), not guessed; ``out_of_plane_sign`` overrides it; without a nominal
the paper's convention applies (B4 below the plane of B1, B2, B3).

Wrong minima: a converged start whose robust s0 exceeds ``wrong_minimum_factor`` is a wrong
local minimum; restart rounds of growing strength follow (:func:`._start.restart_layouts`),
and when none finds a plausible solution the call raises ``ConvergenceError`` with reason
"no_plausible_solution". Random restarts (and Monte Carlo) use ``seed``, or by default a
seed derived from the session's content (SHA-256), so the same input gives the same bytes.

The solver is split into private modules, orchestrated by :func:`self_calibrate`:

* :mod:`._inputs` - validation of the tables, the :class:`._problem.Problem` and weights;
* :mod:`._checks` - counting (under-determined) and geometry (coplanar, singular,
  ill-conditioned) checks;
* :mod:`._start` - start targets, home point estimation, multi-start layouts, the
  wrong-minimum test and the content-derived seed;
* :mod:`._handedness` - the handedness decision from the nominal's out-of-plane evidence;
* :mod:`._solve` - Levenberg-Marquardt solves in the 321 parameterisation;
* :mod:`._stats` - residual statistics (redundancy numbers, w-tests) at a solution;
* :mod:`._rejection` - Huber IRLS, data snooping (readings by Baarda's w, targets of local
  redundancy 1 by a group test, limited by the redundancy) and re-admission of rejected
  readings and targets;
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
from metrology.multilateration._handedness import decide
from metrology.multilateration._inputs import build_problem
from metrology.multilateration._montecarlo import monte_carlo
from metrology.multilateration._problem import Problem, cached_parameter_names
from metrology.multilateration._rejection import (
    Adjustment,
    SnoopingOutcome,
    data_snooping,
    explained_by_gross_errors,
    readmit_rejected,
    readmit_targets,
    reweight,
)
from metrology.multilateration._solve import q_of, select, solve
from metrology.multilateration._start import (
    HOME_CANDIDATES,
    assess,
    assess_fast,
    content_seed,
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
    reject_outliers : iterative data snooping at level ``alpha`` (the largest test above
        its critical value is removed, then re-solve: Baarda's w for single readings, a
        chi-square group test for a whole target with local redundancy 1), at most
        ``max_rejections`` times (default 10 % of the readings), consuming at most
        ``max_rejected_redundancy`` (0.5) of the redundancy the network had before
        snooping and leaving at least ``min_dof`` degrees of freedom; then rejected
        readings and targets that fit the final solution are re-admitted. A stop at a
        limit with a test still above its critical value gives the flag
        "snooping_limit_reached"; removals consuming more than
        ``many_rejections_fraction`` (0.25) of the redundancy give "many_rejections".
    global_alpha : level of the two-sided chi-square test of the variance factor.
    monte_carlo_trials : > 0 re-solves that many noisy copies of the data (GUM S1), batched.
    seed : random seed for Monte Carlo and random restarts; None (default) derives it from
        the session's content (SHA-256 of lengths, sigma, absolute distances, nominal and
        home point), so identical calls give identical results.
    multistart : number of random restarts of the first round (batched) when the first
        solution is a wrong local minimum, or when no nominal layout is given; later rounds
        draw 4 x as many, at several perturbation scales (:func:`._start.restart_layouts`).
    restart_rounds : rounds of restarts tried, each only if the rounds before found no
        plausible solution; if none does, ConvergenceError("no_plausible_solution").
    wrong_minimum_factor : a converged solution whose robust s0 (median-based, so a few
        gross errors do not count) exceeds this is a wrong local minimum: restarted, and
        never returned.
    out_of_plane_sign : -1 / +1 fixes the handedness (sign of z of the station farthest from
        the B1-B2-B3 plane in the nominal, 321 frame), overriding the nominal's evidence;
        None decides from the nominal layout (without one: -1, the paper's convention).
    nominal_sigma : standard uncertainty (mm, per coordinate) of the nominal station
        positions, 100 mm by default (a layout set out from drawings or a tape); it weighs
        the out-of-plane evidence of the handedness. ``home_sigma``: the same for the given
        home point (default ``nominal_sigma``).
    handedness_min_evidence : evidence (sigma units: the nominal's out-of-plane
        coordinates projected on the solution's, over their uncertainty; 3 = a 0.13 %
        chance of the mirror image) below which the handedness is reported undecided.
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
    restart_rounds: int = 3
    nominal_sigma: float = 100.0
    home_sigma: float | None = None
    handedness_min_evidence: float = 3.0
    max_rejected_redundancy: float = 0.5
    min_dof: int = 3
    many_rejections_fraction: float = 0.25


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
    flags : QA flags, each {"code", "severity" ("fail" | "warn"), "message"}; a "fail"
        flag means the result must not pass as a good calibration. Codes (stable):

        * "handedness_undecided" (fail) - the nominal's out-of-plane evidence is below
          ``handedness_min_evidence``: the result may be the mirror image;
        * "handedness_by_convention" (fail) - no nominal layout and no
          ``out_of_plane_sign``: the paper's convention (station 4 at -z) was applied,
          which may be the mirror image;
        * "handedness_option_contradicts_nominal" (warn) - ``out_of_plane_sign`` overrode
          nominal evidence for the other handedness of more than the threshold;
        * "snooping_limit_reached" (fail) - data snooping stopped at a limit
          (max_rejections, redundancy, under-determined) with a test still above its
          critical value: gross errors may remain;
        * "many_rejections" (warn) - removals consumed more than
          ``many_rejections_fraction`` of the redundancy.
    handedness : how the handedness was decided: decided (bool), source ("nominal",
        "option", "convention"), sign (+1 / -1: z of the reference station), reference,
        reflected, evidence (sigma units, > 0 supports the result; None without a nominal),
        mirror_probability, threshold, contributions (per source: station k / home point,
        z_nominal, z_solution, sigma, evidence).
    snooping_summary : with reject_outliers, why snooping stopped (stop, limit_reached,
        statistic, location, dof_initial, dof_removed, readmitted, message); else None.
    seed : the seed the random restarts / Monte Carlo used (given or content-derived),
        None when no random draw was needed.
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
    flags: tuple[dict[str, str], ...] = ()
    handedness: dict[str, Any] | None = None
    snooping_summary: dict[str, Any] | None = None
    seed: int | None = None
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
            "flags": [dict(f) for f in self.flags],
            "handedness": self.handedness,
            "snooping_summary": self.snooping_summary,
            "seed": self.seed,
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
    ConvergenceError : no start value led to a converged solution (reason
        "no_convergence"), or none to a plausible one - every converged start is a wrong
        local minimum (reason "no_plausible_solution", field "lengths").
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
    seed_used: list[int] = []

    def make_rng() -> np.random.Generator:
        # the given seed, else one derived from the session's content (same input, same
        # restarts and Monte Carlo draws, same bytes of result)
        if not seed_used:
            seed_used.append(int(opts.seed) if opts.seed is not None else content_seed(
                lengths, sigma, absolute, absolute_sigma, nominal, home))
        return np.random.default_rng(seed_used[0])

    # ------------------------------------------------------------------ start layout
    if nominal is not None:
        nom = check_nominal(nominal, n, opts.coplanar_tolerance)
        R, t = frame_321(nom)
        S0 = to_frame(R, t, nom)
        H0 = None if home is None else to_frame(R, t, np.asarray(home, float).reshape(3))
        ref_station = 3 + int(np.argmax(np.abs(S0[3:, 2])))
    else:
        R, t = np.eye(3), np.zeros(3)
        S0, H0 = None, None
        ref_station = None

    attempts: list[dict[str, Any]] = []
    fit: SchurLMResult | FastFit | None = None
    best_q = best_T = None
    fast: FastFit | None = None  # the lean solver's result, with its Schur factors
    fprob: FastProblem | None = None
    diag: tuple[np.ndarray, np.ndarray, float] | None = None  # lowest-cost end point
    start_error: GeometryError | None = None  # the nominal start was singular
    good = False  # the solution in ``fit`` is plausible (not a wrong minimum)
    if S0 is not None:
        fprob = FastProblem(prob.y, w0, n, prob.absolute, prob.cols)

        def check_start(N: np.ndarray, regular: np.ndarray) -> None:
            raise_if_singular_start(N, regular, opts)

        def singular(exc: GeometryError) -> None:
            attempts.append({"start": "nominal", "status": 0, "iterations": 0, "cost": None,
                             "variance_factor": None, "robust_s0": None, "accepted": False,
                             "error": exc.message})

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
                except GeometryError as exc:
                    fit = fast = None
                    if kc == 0:
                        # singular at the nominal layout: other starts (below) are tried
                        start_error = exc
                        singular(exc)
                        break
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
        if not good and start_error is None:
            if H0 is None:
                H0b, T0b = estimate_home(prob, S0[None], w0)
                H0s, T0 = H0b[0], T0b[0]
            else:
                H0s = H0
                T0 = start_targets(prob, S0, H0)
            try:
                fit = fast = fast_lm(fprob, pack(S0, H0s), T0,
                                     max_iterations=opts.max_iterations,
                                     xtol=opts.tolerance, check_start=check_start)
            except GeometryError as exc:
                fit = fast = None
                start_error = exc
                singular(exc)
            else:
                good, info = assess_fast(prob, fast, w0, m, "nominal",
                                         opts.wrong_minimum_factor)
                if not good and fast.status > 0:
                    # a few large gross errors can look like a wrong minimum
                    ok, info["gross_error_check"], f2 = _rescue(prob, w0, fprob, fast.q, fast.T,
                                                           opts)
                    if ok and f2 is not None:
                        good = True
                        fit = fast = f2
                    info["accepted"] = good
                attempts.append(info)
        if fast is not None:
            best_q, best_T = fast.q, fast.T
        need_restart = not good
    else:
        need_restart = True
    best_rs0 = attempts[-1]["robust_s0"] if attempts else None

    def degenerate(dq: np.ndarray, dT: np.ndarray, context: str) -> None:
        # GeometryError if the end point is degenerate; after a singular nominal start,
        # the start's error names the cause, with what the other starts gave
        try:
            raise_if_degenerate(prob, w0, dq, dT, opts, context)
        except GeometryError as exc:
            if start_error is None:
                raise
            raise _with_context(start_error, f"other start values: {exc.message}",
                                reason=exc.reason) from exc

    if need_restart:
        fast = None
        rng = make_rng()
        # restart rounds of growing strength, until one finds a plausible solution
        chosen: tuple[float, bool, SchurLMResult | FastFit, np.ndarray, np.ndarray, float
                      ] | None = None
        for rnd in range(max(int(opts.restart_rounds), 1)):
            lays, homes, labels = restart_layouts(prob, S0, H0, opts, rng, rnd)
            if not labels:
                continue
            H0b, T0b = estimate_home(prob, lays, w0)
            given = np.isfinite(homes).all(-1)
            if given.any():
                H0b = np.where(given[:, None], homes, H0b)
                T0b = np.where(given[:, None, None], start_targets(prob, lays, H0b), T0b)
            fitb = solve(prob, w0, lays, H0b, T0b, opts)
            infos = [assess(prob, select(fitb, k), w0, m, labels[k],
                            opts.wrong_minimum_factor) for k in range(lays.shape[0])]
            attempts.extend(i for _g, i in infos)
            costs = np.where(np.isfinite(fitb.cost), fitb.cost, np.inf)
            kb = int(np.argmin(costs))
            if np.isfinite(costs[kb]) and (diag is None or costs[kb] < diag[2]) and (
                    best_q is None or fit is None or not costs[kb] >= fit.cost):
                diag = (q_of(prob, select(fitb, kb)), fitb.points[kb], float(costs[kb]))
            for k, (g, info) in enumerate(infos):
                if not fitb.status[k] > 0:
                    continue
                key = (not g, float(fitb.cost[k]))
                if chosen is None or key < (not chosen[1], chosen[0]):
                    sel = select(fitb, k)
                    chosen = (float(fitb.cost[k]), bool(g), sel, q_of(prob, sel), sel.points,
                              float(info["robust_s0"]))
            if chosen is not None and not chosen[1]:
                # the lowest minimum so far: explained by a few gross errors?
                ok, rinfo, f2 = _rescue(prob, w0, fprob, chosen[3], chosen[4], opts)
                attempts.append({"start": "lowest minimum so far, re-solved after removing "
                                          "its largest gross errors",
                                 "status": int(f2.status) if f2 else 0,
                                 "iterations": int(f2.iterations) if f2 else 0,
                                 "cost": float(f2.cost) if f2 else None,
                                 "variance_factor": None, "robust_s0": None,
                                 "accepted": bool(ok), "gross_error_check": rinfo})
                if ok and f2 is not None:
                    chosen = (float(f2.cost), True, f2, f2.q, f2.T, chosen[5])
            if chosen is not None and chosen[1]:
                break
        if chosen is not None:
            ccost, cgood, cfit, cq, cT, crs0 = chosen
            if cgood or fit is None or not fit.status > 0 or ccost < fit.cost * (1 - 1e-9):
                fit, good, best_rs0 = cfit, cgood, crs0
                best_q, best_T = cq, cT
        if fit is None:
            if diag is not None:
                degenerate(diag[0], diag[1],
                           f"no start value converged ({len(attempts)} attempts)")
            if start_error is not None:
                raise _with_context(start_error, f"no other start value converged "
                                                 f"({len(attempts)} attempts)")
            raise ConvergenceError(
                f"no start value converged ({len(attempts)} attempts); give nominal station "
                "positions", field="nominal")
        if S0 is None:
            check_start_condition(prob, w0, *unpack(best_q, n), best_T, opts, at="solution")
    assert fit is not None and best_q is not None and best_T is not None
    if fit.status <= 0:
        # a solve that fails near a degenerate layout is reported as degenerate geometry
        # (judged at the lowest-cost end point of all attempts)
        dq, dT = (diag[0], diag[1]) if diag is not None else (best_q, best_T)
        degenerate(dq, dT, f"the solve did not converge ({TERMINATION[int(fit.status)]} "
                           f"after {int(fit.iterations)} iterations)")
        raise ConvergenceError(
            f"self-calibration did not converge: {TERMINATION[int(fit.status)]} after "
            f"{int(fit.iterations)} iterations", field="lengths")
    if not good:
        # a wrong minimum no start explains: residuals far beyond the noise everywhere
        context = (f"the solve did not converge to a plausible solution from any of "
                   f"{len(attempts)} start values (robust s0 {best_rs0:.3g} at the best, "
                   f"limit {opts.wrong_minimum_factor:g})")
        degenerate(best_q, best_T, context)
        if start_error is not None:
            raise _with_context(start_error, context)
        raise ConvergenceError(
            f"no plausible solution: {context}. The lowest minimum found leaves most "
            f"residuals about {best_rs0:.3g} times the stated sigma: a wrong local minimum "
            "(give better nominal station positions or the home point), more gross errors "
            "than the redundancy can identify, or data that do not fit the stated sigma",
            field="lengths", reason="no_plausible_solution")

    # ------------------------------------------------------------------ handedness
    q, T = best_q, best_T
    S, H = unpack(q, n)
    z_sol = np.concatenate([S[3:, 2], [H[2]] if home is not None and nominal is not None
                            else []])
    src = [f"station {i + 1}" for i in range(3, n)]
    if nominal is not None:
        pts = np.asarray(nominal, float)
        sig = [float(opts.nominal_sigma)] * n
        if home is not None:
            pts = np.vstack([pts, np.asarray(home, float).reshape(1, 3)])
            sig.append(float(opts.home_sigma if opts.home_sigma is not None
                             else opts.nominal_sigma))
            src.append("home point")
        ref = (ref_station or 3) - 3
        reflected, hand = decide(pts, src, np.array(sig), z_sol,
                                 opts.out_of_plane_sign or None, ref,
                                 opts.handedness_min_evidence)
    else:
        ref = int(np.argmax(np.abs(S[3:, 2])))
        reflected, hand = decide(None, src, None, z_sol, opts.out_of_plane_sign or None,
                                 ref, opts.handedness_min_evidence)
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
    try:
        check_final_condition(prob, w_use, q, T, st, opts,
                              fast.Nred if fast is not None and not reflected else None)
    except GeometryError as exc:
        if start_error is None:
            raise
        raise _with_context(start_error, f"the other start values led to: {exc.message}",
                            reason=exc.reason) from exc
    adj = Adjustment(q=q, T=T, w=w_use, w0=w0, factor=np.ones_like(w0), active=active, st=st,
                     history=history, iterations=iterations, status=status, pdop=pdop_fast)
    if opts.robust == "huber":
        reweight(prob, adj, opts)
    snooping: SnoopingOutcome | None = None
    if opts.reject_outliers:
        snooping = SnoopingOutcome(dof_initial=adj.st.dof)
        for _cycle in range(3):
            data_snooping(prob, adj, opts, crit, max_rej, snooping)
            back: list[dict[str, Any]] = []
            if adj.rejected:
                # re-admission: a reading or target rejected while other gross errors were
                # still present is re-tested against the current solution and put back if
                # it fits (its test within the critical value); then snooping goes on
                readmit_rejected(prob, adj, opts, crit)
                back = readmit_targets(prob, adj, opts)
                snooping.readmitted.extend(back)
            if not back:
                break
        snooping.dof_removed = snooping.dof_initial - adj.st.dof

    # ------------------------------------------------------------------ datum and output
    if rng is None and opts.monte_carlo_trials > 0:
        rng = make_rng()
    flags = _flags(hand, snooping, opts, len(adj.rejected))
    return _finalise(prob, adj, opts, R, t, nominal, attempts, reflected, crit, rng,
                     flags=flags, handedness=hand,
                     snooping=snooping.to_dict() if snooping is not None else None,
                     seed=seed_used[0] if seed_used else None)


def _rescue(prob: Problem, w0: np.ndarray, fprob: FastProblem | None, q: np.ndarray,
            T: np.ndarray, opts: SelfCalOptions
            ) -> tuple[bool, dict[str, Any], FastFit | None]:
    """A converged end point that looks like a wrong minimum, tested for a few large gross
    errors instead (:func:`._rejection.explained_by_gross_errors`); if they explain it, the
    least-squares solution of all the data re-solved from the cleaned one (the plausible
    solution, gross errors included; snooping, if asked for, removes them later).
    Returns (plausible, figures, that solution)."""
    ok, rinfo, qr, Tr, act = explained_by_gross_errors(prob, w0, q, T, opts,
                                                       opts.wrong_minimum_factor)
    if not ok:
        return False, rinfo, None
    if not act.all():  # removed targets: trilaterated from the cleaned solution
        Tr = np.where(act[:, None], Tr, start_targets(prob, *unpack(qr, prob.n)))
    fp = fprob if fprob is not None else FastProblem(prob.y, w0, prob.n, prob.absolute,
                                                     prob.cols)
    f2 = fast_lm(fp, qr, Tr, max_iterations=opts.max_iterations, xtol=opts.tolerance)
    if not f2.status > 0:
        rinfo["plausible"] = False
        return False, rinfo, None
    _g, info2 = assess_fast(prob, f2, w0, T.shape[0], "", opts.wrong_minimum_factor)
    rinfo["least_squares_robust_s0"] = info2["robust_s0"]
    return True, rinfo, f2


def _with_context(err: GeometryError, context: str, reason: str | None = None
                  ) -> GeometryError:
    """``err`` (the nominal start's singularity) with what the other starts gave."""
    return GeometryError(f"{err.message}; {context}", field=err.field,
                         reason=reason or err.reason)


def _flags(hand: dict[str, Any], snooping: SnoopingOutcome | None, opts: SelfCalOptions,
           n_rejected: int) -> tuple[dict[str, str], ...]:
    """The QA flags of a result (codes documented in :class:`SelfCalResult`)."""
    flags: list[dict[str, str]] = []
    ev = hand.get("evidence")
    if not hand["decided"]:
        if hand["source"] == "nominal":
            flags.append({"code": "handedness_undecided", "severity": "fail", "message": (
                f"the nominal layout cannot decide the handedness: its out-of-plane evidence "
                f"is {ev:.2f} sigma (at least {opts.handedness_min_evidence:g} needed, "
                f"nominal sigma {opts.nominal_sigma:g} mm): the result may be the mirror "
                "image of the layout; give out_of_plane_sign, the home point or a nominal "
                "with a clearer out-of-plane geometry")})
        else:
            # a guess is not a decision: the mirror image is a left-handed copy of the
            # cell, wrong for every later measurement, so this fails the verdict
            flags.append({"code": "handedness_by_convention", "severity": "fail",
                          "message": "no nominal layout: the handedness is the convention "
                                     f"(station {hand['reference'].split()[-1]} at "
                                     f"{'+' if hand['sign'] > 0 else '-'}z of the B1-B2-B3 "
                                     "plane); the data cannot tell a layout from its mirror "
                                     "image: give nominal positions or out_of_plane_sign"})
    elif hand["source"] == "option" and ev is not None and ev < -opts.handedness_min_evidence:
        flags.append({"code": "handedness_option_contradicts_nominal", "severity": "warn",
                      "message": f"out_of_plane_sign overrides a nominal layout that "
                                 f"supports the other handedness by {-ev:.2f} sigma"})
    if snooping is not None:
        if snooping.limit_reached:
            what = {"max_rejections": f"max_rejections ({n_rejected}) reached",
                    "redundancy": "a further removal would consume more than "
                                  f"{opts.max_rejected_redundancy:.0%} of the redundancy "
                                  f"(dof {snooping.dof_initial}) or leave fewer than "
                                  f"{opts.min_dof} degrees of freedom",
                    "under_determined": "a further removal would make the network "
                                        "under-determined"}.get(snooping.stop, snooping.stop)
            snooping.message = (f"data snooping stopped after {n_rejected} removal(s): {what}; "
                                f"the largest test is still {snooping.statistic:.3g} "
                                f"(critical {baarda_critical(opts.alpha):.3g})")
            flags.append({"code": "snooping_limit_reached", "severity": "fail",
                          "message": snooping.message + ": gross errors may remain"})
        else:
            snooping.message = (f"data snooping: {n_rejected} removal(s), no remaining test "
                                "above its critical value")
        if snooping.dof_removed > opts.many_rejections_fraction * snooping.dof_initial:
            flags.append({"code": "many_rejections", "severity": "warn", "message": (
                f"{n_rejected} removal(s) consumed {snooping.dof_removed} of the "
                f"{snooping.dof_initial} degrees of freedom (more than "
                f"{opts.many_rejections_fraction:.0%}): the calibration rests on a reduced "
                "data set")})
    return tuple(flags)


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
              reflected: bool, crit: float, rng: np.random.Generator | None, *,
              flags: tuple[dict[str, str], ...] = (), handedness: dict[str, Any] | None = None,
              snooping: dict[str, Any] | None = None, seed: int | None = None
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
        if rng is None:  # (self_calibrate passes one; the content seed when none is given)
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
    if flags:
        msg_parts.append("flags: " + ", ".join(f"{f['code']} ({f['severity']})"
                                               for f in flags))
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
        options=opts, flags=flags, handedness=handedness, snooping_summary=snooping,
        seed=seed, coverage=coverage_summary(coverage_dof(s02, st.dof)))


def with_options(options: SelfCalOptions, **changes: Any) -> SelfCalOptions:
    """Copy of ``options`` with ``changes`` (convenience for callers)."""
    return replace(options, **changes)
