"""Benchmarks of the multilateration engine against straightforward scipy baselines.

Run:  .venv/bin/python bench/bench_multilateration.py [--quick]

Exit status 0 when every target of the issue is met, 1 otherwise (a summary is printed).
The targets are judged, as the issue defines them, against the straightforward
least_squares implementation (each of whose timings reproduces the issue's reference
figure on this machine); the tuned baselines' ratios are printed beside them.
Every figure is measured in the same run as its baseline (same data, same start values):

1. one 4-station x 20-target self-calibration (Table 1 setup, starts truth +- 200 mm)
   vs two scipy.optimize.least_squares calibrations of the same problem from the same start
   values, each with the analytic vectorised Jacobian, its start targets and the covariance
   s0^2 (J^T J)^-1: the *straightforward* one (least_squares with its defaults: method
   "trf", tolerances 1e-8; the issue's reference, "about 4 ms" on this machine) and a
   *tuned* one (method "lm", MINPACK, the fastest of its methods here, xtol 1e-10 as ours,
   ftol 1e-12);
2. 1000 Monte Carlo trials (GUM S1) batched vs Python loops of those calibrations
   (straightforward and tuned: each from the start values; strict: each tuned
   least_squares started at the solution);
3. 8 stations x 5,000 and 10,000 targets with the full covariance of the system
   parameters vs least_squares with the analytic sparse (CSR) Jacobian ("trf", lsmr,
   x_scale "jac"; the issue's reference, "about 0.55 s" for 5,000 targets) plus a sparse LU
   for the covariance;
4. memory: tracemalloc peak of a self-calibration at two sizes (should scale ~ m);
5. 1,000,000 points trilaterated with full covariance (noise + calibration).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc

# as the service's workers run (service/__init__.py: one BLAS thread per process unless
# LVMCAL_BLAS_THREADS / OPENBLAS_NUM_THREADS say otherwise); set before numpy loads its BLAS.
# The baselines run under the same setting.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, os.environ.get("LVMCAL_BLAS_THREADS", "1"))

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402
from scipy.sparse.linalg import splu  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from metrology.multilateration import SelfCalOptions, self_calibrate, trilaterate  # noqa: E402
from metrology.multilateration._fast import FastProblem, fast_lm  # noqa: E402
from metrology.multilateration.model import (  # noqa: E402
    frame_321,
    free_columns,
    linear_trilateration,
    pack,
    unpack,
)
from metrology.multilateration.simulate import (  # noqa: E402
    exact_lengths,
    paper_layout,
    perturb,
    random_targets,
    ring_layout,
)

SIGMA = 0.001


# --------------------------------------------------------------------------- baseline model
def _baseline_fun(n, m, L, cols, sparse_jac=False):
    """Residual and analytic Jacobian of the same problem for least_squares:
    x = [theta, targets], residuals (computed - observed) / sigma over the present readings.
    The Jacobian is assembled with vectorised numpy (no Python loop over targets): dense,
    or with ``sparse_jac`` a CSR matrix (all readings present)."""
    p = len(cols)
    valid = np.isfinite(L)
    ar = np.arange(n)
    am = np.arange(m)

    def unpack_x(x):
        q = np.zeros(3 * n + 3)
        q[cols] = x[:p]
        S, H = unpack(q, n)
        return S, H, x[p:].reshape(m, 3)

    def fun(x):
        S, H, T = unpack_x(x)
        d = np.linalg.norm(T[:, None] - S[None], axis=-1)
        d0 = np.linalg.norm(H - S, axis=-1)
        r = (d - d0) - L
        return (r[valid] / SIGMA)

    def blocks(x):
        """Unit vectors u (m, n, 3) and the system-parameter Jacobian (m, n, p)."""
        S, H, T = unpack_x(x)
        dT = T[:, None] - S[None]
        u = dT / np.linalg.norm(dT, axis=-1)[..., None]
        u0 = (H - S) / np.linalg.norm(H - S, axis=-1)[:, None]
        Jq = np.zeros((m, n, n + 1, 3))
        Jq[:, ar, ar, :] = u0[None] - u
        Jq[:, :, n, :] = -u0[None]
        return u, Jq.reshape(m, n, -1)[:, :, cols]

    def jac(x):
        u, Js = blocks(x)
        Jt = np.zeros((m, n, m, 3))
        Jt[am[:, None], ar[None, :], am[:, None], :] = u
        J = np.concatenate([Js, Jt.reshape(m, n, -1)], axis=-1)
        return J[valid] / SIGMA

    if not sparse_jac:
        return fun, jac
    assert valid.all()
    rows = np.repeat(np.arange(m * n), p + 3)
    tcol = p + 3 * np.repeat(am, n)[:, None] + np.arange(3)
    ccol = np.concatenate([np.broadcast_to(np.arange(p), (m * n, p)), tcol], axis=1).ravel()

    def jac_sparse(x):
        u, Js = blocks(x)
        data = np.concatenate([Js.reshape(m * n, p), u.reshape(m * n, 3)], axis=1)
        return sp.csr_matrix((data.ravel() / SIGMA, (rows, ccol)), shape=(m * n, p + 3 * m))

    return fun, jac_sparse


def _start(S_true, H_true, L, rng, amount):
    """Same start values for both solvers: perturbed stations/home (the paper's truth +-
    amount) and, for the baseline, their 321-frame form with targets trilaterated."""
    nom = perturb(S_true, amount, rng)
    h0 = perturb(H_true, amount, rng)
    S0, H0, T0 = _baseline_start(nom, h0, L)
    return nom, h0, S0, H0, T0


def _baseline_start(nom, h0, L):
    """The baseline's own start-value step (timed with it): 321 frame and targets by
    linear trilateration from the start layout, as self_calibrate does."""
    R, t = frame_321(nom)
    S0 = (nom - t) @ R.T
    H0 = (h0 - t) @ R.T
    rho = L + np.linalg.norm(H0 - S0, axis=1)
    T0 = linear_trilateration(S0, rho, H0[None])
    return S0, H0, T0


def _baseline_calibration(L, nom, h0, cols, n=4, with_covariance=True, tuned=True):
    """One least_squares calibration: start values, the solve with the analytic Jacobian
    and the covariance s0^2 (J^T J)^-1 of the system parameters from its Jacobian.

    tuned=False is the straightforward call (least_squares' defaults: "trf", ftol = xtol =
    gtol = 1e-8); tuned=True uses MINPACK LM with xtol 1e-10 (self_calibrate's default step
    tolerance) and ftol 1e-12."""
    m = L.shape[0]
    S0, H0, T0 = _baseline_start(nom, h0, L)
    x0 = np.concatenate([pack(S0, H0)[cols], T0.ravel()])
    fun, jac = _baseline_fun(n, m, L, cols)
    if tuned:
        res = least_squares(fun, x0, jac=jac, method="lm", xtol=1e-10, ftol=1e-12)
    else:
        res = least_squares(fun, x0, jac=jac)
    cov = None
    if with_covariance:
        J = res.jac
        dof = J.shape[0] - J.shape[1]
        s02 = 2 * res.cost / dof
        cov = np.linalg.inv(J.T @ J)[:len(cols), :len(cols)] * s02  # J is in units of sigma
    return res, cov


def bench_single(repeats: int) -> dict:
    """Case 1; every session is solved by all contenders in turn (same data, same starts)."""
    S, H = paper_layout()
    cols = free_columns(4, "321")
    t = dict.fromkeys(("straight", "tuned", "ours", "home", "core"), 0.0)
    diff = dict.fromkeys(("straight", "tuned"), 0.0)
    sdiff = dict.fromkeys(("straight", "tuned"), 0.0)
    for k in range(repeats):
        rng = np.random.default_rng(k)
        T = random_targets(20, rng)
        L, _ = exact_lengths(S, H, T)
        L = L + SIGMA * rng.standard_normal(L.shape)
        nom, h0, S0, H0, T0 = _start(S, H, L, rng, 200.0)
        base = {}
        for name, tuned in (("straight", False), ("tuned", True)):
            t0 = time.perf_counter()
            base[name] = _baseline_calibration(L, nom, h0, cols, tuned=tuned)
            t[name] += time.perf_counter() - t0
        t0 = time.perf_counter()
        res = self_calibrate(L, SIGMA, nominal=nom, home=h0)
        t["ours"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        self_calibrate(L, SIGMA, nominal=nom)  # the service's call: home point estimated
        t["home"] += time.perf_counter() - t0
        prob = FastProblem(L, np.full(L.shape, 1 / SIGMA ** 2), 4, False, cols)
        t0 = time.perf_counter()
        core = fast_lm(prob, pack(S0, H0), T0)
        t["core"] += time.perf_counter() - t0
        assert core.status > 0 and res.converged
        for name, (b, cov_b) in base.items():
            assert b.success
            diff[name] = max(diff[name], float(np.max(np.abs(b.x[:9] - res.parameters))))
            sdiff[name] = max(sdiff[name], float(np.max(np.abs(
                np.sqrt(np.diag(cov_b) / np.diag(res.covariance)) - 1))))
    out = {f"{k}_ms": 1e3 * v / repeats for k, v in t.items()}
    for b in ("straight", "tuned"):
        for c in ("ours", "home", "core"):
            out[f"ratio_{c}_vs_{b}"] = t[b] / t[c]
        out[f"max_param_diff_mm_{b}"] = diff[b]
        out[f"max_sigma_rel_diff_{b}"] = sdiff[b]
    return out


def bench_monte_carlo(trials: int) -> dict:
    S, H = paper_layout()
    cols = free_columns(4, "321")
    rng = np.random.default_rng(42)
    T = random_targets(20, rng)
    L, _ = exact_lengths(S, H, T)
    L = L + SIGMA * rng.standard_normal(L.shape)
    nom, h0, *_ = _start(S, H, L, rng, 200.0)
    t = time.perf_counter()
    res0 = self_calibrate(L, SIGMA, nominal=nom, home=h0)
    t_plain = time.perf_counter() - t
    t = time.perf_counter()
    res = self_calibrate(L, SIGMA, nominal=nom, home=h0,
                         options=SelfCalOptions(monte_carlo_trials=trials, seed=1))
    t_total = time.perf_counter() - t
    t_ours = t_total - t_plain
    # fair baseline: each trial is one straightforward calibration of perturbed data from
    # the same start values as the original calibration (no per-trial covariance)
    rngb = np.random.default_rng(2)
    vals = []
    t = time.perf_counter()
    for _ in range(trials):
        Ls = L + SIGMA * rngb.standard_normal(L.shape)
        b, _cov = _baseline_calibration(Ls, nom, h0, cols, with_covariance=False)
        vals.append(b.x[:9])
    t_fair = time.perf_counter() - t
    # the same loop with the straightforward (default) least_squares call: the issue's
    # reference ("about 4.5 s" for 1000 trials)
    t = time.perf_counter()
    for _ in range(trials):
        Ls = L + SIGMA * rngb.standard_normal(L.shape)
        _baseline_calibration(Ls, nom, h0, cols, with_covariance=False, tuned=False)
    t_straight = time.perf_counter() - t
    # stricter baseline: least_squares started at the solution (as our batched trials are)
    x_sol = np.concatenate([res0.parameters, res0.targets.ravel()])
    vals2 = []
    t = time.perf_counter()
    for _ in range(trials):
        Ls = L + SIGMA * rngb.standard_normal(L.shape)
        fun, jac = _baseline_fun(4, 20, Ls, cols)
        vals2.append(least_squares(fun, x_sol, jac=jac, method="lm", xtol=1e-10,
                                   ftol=1e-12).x[:9])
    t_strict = time.perf_counter() - t
    mc = res.monte_carlo
    return {"trials": trials, "fair_baseline_s": t_fair, "strict_baseline_s": t_strict,
            "straight_baseline_s": t_straight, "ratio_straight": t_straight / t_ours,
            "ours_s": t_ours, "ours_total_s": t_total, "ratio_fair": t_fair / t_ours,
            "ratio_strict": t_strict / t_ours, "mc_over_linear": mc["ratio"],
            "fair_over_ours_sigma": (np.std(vals, axis=0, ddof=1)
                                     / np.array(mc["sigmas"])).tolist(),
            "strict_over_ours_sigma": (np.std(vals2, axis=0, ddof=1)
                                       / np.array(mc["sigmas"])).tolist()}


def _big_session(m: int, seed: int = 0):
    S = ring_layout(8)
    H = np.array([1500.0, 1500.0, 2000.0])
    rng = np.random.default_rng(seed)
    T = random_targets(m, rng)
    L, _ = exact_lengths(S, H, T)
    L = L + SIGMA * rng.standard_normal(L.shape)
    return S, H, L, rng


def bench_large(m: int, with_baseline: bool = True) -> dict:
    n = 8
    S, H, L, rng = _big_session(m)
    cols = free_columns(n, "321")
    p = len(cols)
    nom, h0, S0, H0, T0 = _start(S, H, L, rng, 20.0)
    t = time.perf_counter()
    res = self_calibrate(L, SIGMA, nominal=nom, home=h0)
    t_ours = time.perf_counter() - t
    out = {"m": m, "ours_s": t_ours, "iterations": res.iterations}
    if with_baseline:
        x0 = np.concatenate([pack(S0, H0)[cols], T0.ravel()])
        fun, jac = _baseline_fun(n, m, L, cols, sparse_jac=True)
        t = time.perf_counter()
        base = least_squares(fun, x0, jac=jac, method="trf", tr_solver="lsmr", xtol=1e-10,
                             ftol=1e-10, x_scale="jac")
        J = sp.csc_matrix(base.jac)
        N = (J.T @ J).tocsc()
        lu = splu(N)
        E = np.zeros((p + 3 * m, p))
        E[:p, :p] = np.eye(p)
        cov_base = lu.solve(E)[:p] * SIGMA ** 0  # (J/sigma)^T (J/sigma) -> mm^2 directly
        t_base = time.perf_counter() - t
        out.update({"baseline_s": t_base, "ratio": t_base / t_ours,
                    "baseline_nfev": int(base.nfev),
                    "max_param_diff_mm": float(np.max(np.abs(base.x[:p] - res.parameters))),
                    "sigma_ratio_max_dev": float(np.max(np.abs(
                        np.sqrt(np.diag(cov_base)) /
                        np.sqrt(np.diag(res.covariance_apriori)) - 1)))})
    return out


def bench_memory(sizes=(2500, 10000)) -> dict:
    out = {}
    for m in sizes:
        S, H, L, rng = _big_session(m, seed=1)
        nom = perturb(S, 20, rng)
        tracemalloc.start()
        self_calibrate(L, SIGMA, nominal=nom, home=H)
        _cur, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        out[m] = peak / 1e6
    a, b = sizes
    out["ratio"] = out[b] / out[a]
    out["size_ratio"] = b / a
    return out


def bench_trilateration(k: int) -> dict:
    S, H = paper_layout()
    rng = np.random.default_rng(5)
    T = random_targets(20, rng)
    L, _ = exact_lengths(S, H, T)
    L = L + SIGMA * rng.standard_normal(L.shape)
    cal = self_calibrate(L, SIGMA, nominal=perturb(S, 200, rng), home=H).calibration
    P = random_targets(k, rng)
    Lp, _ = exact_lengths(cal.stations, cal.home, P)
    Lp += SIGMA * rng.standard_normal(Lp.shape)
    t = time.perf_counter()
    res = trilaterate(cal, Lp, SIGMA)
    t_cov = time.perf_counter() - t
    t = time.perf_counter()
    trilaterate(cal, Lp, SIGMA, include_calibration_covariance=False)
    t_nocov = time.perf_counter() - t
    return {"points": k, "with_covariance_s": t_cov, "noise_only_s": t_nocov,
            "ok": int(res.ok.sum()), "rms_error_mm": float(np.sqrt(np.nanmean(
                np.sum((res.points - P) ** 2, axis=1))))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller sizes (smoke run)")
    args = ap.parse_args()
    q = args.quick
    print(f"numpy {np.__version__}, cpus {os.cpu_count()}, load average "
          f"{os.getloadavg()[0]:.2f}, OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}")
    targets: list[tuple[str, float, str, bool, str]] = []
    single = bench_single(5 if q else 40)
    for b, label in (("straight", "straightforward least_squares (defaults: trf)"),
                     ("tuned", "tuned least_squares (lm, xtol 1e-10)")):
        print(f"[1] 4x20 calibration, {label} + start values + covariance "
              f"{single[b + '_ms']:.2f} ms: self_calibrate {single['ours_ms']:.3f} ms "
              f"(x{single['ratio_ours_vs_' + b]:.1f}), home point estimated "
              f"{single['home_ms']:.2f} ms (x{single['ratio_home_vs_' + b]:.1f}), solver core "
              f"{single['core_ms']:.3f} ms (x{single['ratio_core_vs_' + b]:.1f}); max |diff| "
              f"{single['max_param_diff_mm_' + b]:.1e} mm, sigma rel diff "
              f"{single['max_sigma_rel_diff_' + b]:.1e}")
    r1 = single["ratio_ours_vs_straight"]
    targets.append(("one calibration vs straightforward least_squares", r1, ">= 5x", r1 >= 5,
                    f"vs tuned lm x{single['ratio_ours_vs_tuned']:.1f}"))
    mc = bench_monte_carlo(100 if q else 1000)
    print(f"[2] {mc['trials']} MC trials: batched {mc['ours_s']:.4f} s "
          f"(self_calibrate incl. MC {mc['ours_total_s']:.4f} s); loop of straightforward "
          f"calibrations {mc['straight_baseline_s']:.2f} s (x{mc['ratio_straight']:.0f}); "
          f"fair baseline (loop of tuned calibrations from the start values) "
          f"{mc['fair_baseline_s']:.2f} s (x{mc['ratio_fair']:.0f}); strict baseline (tuned, "
          f"loop from the solution) "
          f"{mc['strict_baseline_s']:.2f} s (x{mc['ratio_strict']:.0f}); MC/linear sigma "
          f"{np.round(mc['mc_over_linear'], 3).tolist()}; baseline/ours sigma "
          f"{np.round(mc['fair_over_ours_sigma'], 2).tolist()}")
    r2 = mc["ratio_straight"]
    targets.append((f"{mc['trials']} Monte Carlo trials vs a loop of straightforward "
                    "calibrations", r2, ">= 50x", r2 >= 50,
                    f"vs tuned lm loop x{mc['ratio_fair']:.0f}, vs tuned lm from the solution "
                    f"x{mc['ratio_strict']:.0f}"))
    for m in ((1000,) if q else (5000, 10000)):
        lg = bench_large(m)
        print(f"[3] 8 x {m} targets + covariance: least_squares(sparse analytic jac) "
              f"{lg['baseline_s']:.2f} s, ours {lg['ours_s']:.3f} s (x{lg['ratio']:.1f}); "
              f"max |diff| {lg['max_param_diff_mm']:.1e} mm, sigma dev "
              f"{lg['sigma_ratio_max_dev']:.1e}")
        targets.append((f"8 x {m} targets + covariance vs sparse least_squares",
                        lg["ratio"], ">= 5x", lg["ratio"] >= 5, ""))
    mem = bench_memory((500, 2000) if q else (2500, 10000))
    sizes = [k for k in mem if isinstance(k, int)]
    print("[4] tracemalloc peak: " + ", ".join(f"m={k}: {mem[k]:.1f} MB" for k in sizes) +
          f"; peak ratio {mem['ratio']:.2f} for size ratio {mem['size_ratio']:.0f}")
    lin = mem["ratio"] / mem["size_ratio"]
    targets.append(("memory peak ratio / size ratio", lin, "<= 1.2 (linear)", lin <= 1.2, ""))
    tr = bench_trilateration(100_000 if q else 1_000_000)
    print(f"[5] {tr['points']} points trilaterated: with covariance "
          f"{tr['with_covariance_s']:.2f} s, noise-only {tr['noise_only_s']:.2f} s "
          f"({tr['ok']} ok, rms error {tr['rms_error_mm']:.2e} mm)")
    if not q:
        tt = tr["with_covariance_s"]
        targets.append(("1,000,000 points trilaterated with covariance, s", tt, "< 5 s",
                        tt < 5, ""))
    print("targets" + (" (--quick: smaller sizes, indicative only)" if q else "") + ":")
    for name, fig, want, ok, also in targets:
        print(f"  {'met    ' if ok else 'NOT MET'} {name}: {fig:.3g} ({want})"
              + (f"; {also}" if also else ""))
    sys.exit(0 if all(t[3] for t in targets) else 1)


if __name__ == "__main__":
    main()
