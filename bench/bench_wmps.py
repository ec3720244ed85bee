"""Benchmark of the batched wMPS positioning engine.

Run: ``.venv/bin/python bench/bench_wmps.py [--points 100000] [--loop-points 2000]``

* 100,000 receivers seen by 4 transmitters, dynamically weighted angle-domain solver
  (``method="angle-dynamic"``, weights from 5 reference receivers) with per-point covariance
  including the orientation calibration's pose covariance (target < 1 s).
* The same problem solved point by point with ``scipy.optimize.least_squares`` for a few
  thousand points, in the same run, three ways (covariance from the final Jacobian in all):
  (a) "library": the plain call (default 'trf', finite-difference Jacobian) on the library's
      own forward model ``metrology.wmps.forward`` -- the natural per-point loop, the
      reference of the >= 200x target;
  (b) "lean": the plain call on a hand-written residual vectorised over the planes;
  (c) "tuned": analytic Jacobian and 'lm' on the lean residual.
  Wall and CPU times are printed, with the load average (the machine may be shared).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from metrology.wmps import (
    ReferenceField,
    WmpsCalibration,
    calibrate_orientation,
    forward,
    position,
    wrap_pi,
)
from metrology.wmps.simulate import (
    RegionalSigma,
    calibration_scenario,
    simulate_scans,
)


def per_point_library(cal: WmpsCalibration, theta: np.ndarray, sigma: np.ndarray,
                      x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-point least_squares on the library's forward model (comparator a)."""
    trs = list(cal.transmitters)
    out = np.empty((theta.shape[0], 3))
    covs = np.empty((theta.shape[0], 3, 3))
    for k in range(theta.shape[0]):
        th, s = theta[k], sigma[k]

        def fun(x: np.ndarray, th=th, s=s) -> np.ndarray:
            return (wrap_pi(th - forward(trs, x[None])[0]) / s).ravel()

        r = least_squares(fun, x0[k])
        out[k] = r.x
        covs[k] = np.linalg.inv(r.jac.T @ r.jac)
    return out, covs


def per_point_scipy(cal: WmpsCalibration, theta: np.ndarray, sigma: np.ndarray,
                    x0: np.ndarray, tuned: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-point least_squares on a lean residual (comparators b and c)."""
    P = np.stack([tr.planes for tr in cal.transmitters])
    R = np.stack([tr.R for tr in cal.transmitters])
    T = np.stack([tr.T for tr in cal.transmitters])
    a, b, c, d = (P[:, :, i] for i in range(4))
    out = np.empty((theta.shape[0], 3))
    covs = np.empty((theta.shape[0], 3, 3))
    for k in range(theta.shape[0]):
        th, s = theta[k], sigma[k]

        def fun(x: np.ndarray, th=th, s=s) -> np.ndarray:
            p = R @ x + T
            u = a * p[:, 0, None] + b * p[:, 1, None]
            v = b * p[:, 0, None] - a * p[:, 1, None]
            h = c * p[:, 2, None] + d
            pred = np.arcsin(np.clip(-h / np.hypot(u, v), -1, 1)) - np.arctan2(u, v)
            return (wrap_pi(th - pred) / s).ravel()

        def jac(x: np.ndarray, s=s) -> np.ndarray:
            p = R @ x + T
            u = a * p[:, 0, None] + b * p[:, 1, None]
            v = b * p[:, 0, None] - a * p[:, 1, None]
            h = c * p[:, 2, None] + d
            rho2 = u * u + v * v
            D = np.sqrt(np.maximum(rho2 - h * h, 1e-300))
            al = (h * u / D - v) / rho2
            be = (h * v / D + u) / rho2
            du = a[..., None] * R[:, None, 0] + b[..., None] * R[:, None, 1]
            dv = b[..., None] * R[:, None, 0] - a[..., None] * R[:, None, 1]
            dh = c[..., None] * R[:, None, 2]
            J = al[..., None] * du + be[..., None] * dv - dh / D[..., None]
            return -(J / s[..., None]).reshape(-1, 3)

        if tuned:
            r = least_squares(fun, x0[k], jac=jac, method="lm", xtol=1e-12, ftol=1e-12)
        else:
            r = least_squares(fun, x0[k])
        out[k] = r.x
        covs[k] = np.linalg.inv(r.jac.T @ r.jac)
    return out, covs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--loop-points", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    # a calibrated 4-transmitter network (the calibration carries a pose covariance)
    sc = calibration_scenario(rng, n_transmitters=4, n_control=12, n_free=30, sigma=1e-5)
    cal_res = calibrate_orientation(sc.transmitters_nominal, sc.theta, sc.sigma,
                                    control=sc.control)
    cal = cal_res.calibration
    truth = sc.transmitters_true
    lo, hi = np.array([1000.0, 1000.0, 300.0]), np.array([5000.0, 5000.0, 2500.0])
    centres = rng.uniform(lo, hi, (5, 3))
    smap = RegionalSigma(centres, rng.uniform(5e-6, 4e-5, (5, 4, 2)))
    refs = ReferenceField.from_scans(simulate_scans(truth, centres, smap, rng, n_scans=200),
                                     transmitters=cal)
    X = rng.uniform(lo, hi, (args.points, 3))
    theta = simulate_scans(truth, X, smap, rng)

    times, cpu = [], []
    res = None
    for _ in range(args.repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        res = position(cal, theta, method="angle-dynamic", references=refs)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    assert res is not None
    t_best, t_med = min(times), statistics.median(times)
    ok = res.ok
    err = np.linalg.norm(res.positions[ok] - X[ok], axis=1)

    # per-point scipy loops on the first loop-points points, same weights, linear start
    n_loop = min(args.loop_points, args.points)
    lin = position(cal, theta[:n_loop], method="linear", sigma=1e-5)
    sig = res.sigma[:n_loop]
    loops = {}
    for kind in ("library", "lean", "tuned"):
        n_l = n_loop if kind == "library" else min(n_loop, 1000)
        t0 = time.perf_counter()
        if kind == "library":
            xs, cs = per_point_library(cal, theta[:n_l], sig[:n_l], lin.positions[:n_l])
        else:
            xs, cs = per_point_scipy(cal, theta[:n_l], sig[:n_l], lin.positions[:n_l],
                                     kind == "tuned")
        dt = time.perf_counter() - t0
        agree = float(np.max(np.abs(xs - res.positions[:n_l])))
        cn = res.covariance_noise[:n_l]
        cov_agree = float(np.max(np.abs(cs - cn) / np.abs(cn).max(axis=(1, 2))[:, None, None]))
        loops[kind] = (n_l, dt, agree, cov_agree)

    per_batch = t_best / args.points
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
          f"cores: {os.cpu_count()}, load average at end: "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"batched angle-dynamic + covariance (incl. calibration), {args.points} points x "
          f"4 transmitters: wall best {t_best:.3f} s, median {t_med:.3f} s of {args.repeats} "
          f"(all: {', '.join(f'{t:.3f}' for t in times)}); CPU best {min(cpu):.3f} s")
    print(f"  status ok: {ok.mean():.4%}; mean 3D error {err.mean():.4f} mm; "
          f"median iterations {np.median(res.iterations):.0f}; "
          f"{per_batch * 1e6:.2f} us/point")
    speedup = 0.0
    for kind, name in (("library", "(a) least_squares on metrology.wmps.forward"),
                       ("lean", "(b) least_squares on a lean residual"),
                       ("tuned", "(c) least_squares, lean residual, analytic jac, lm")):
        n_l, dt, agree, cov_agree = loops[kind]
        sp = (dt / n_l) / per_batch
        if kind == "library":
            speedup = sp
        print(f"per-point {name}, {n_l} points: {dt:.3f} s = {dt / n_l * 1e3:.3f} ms/point "
              f"-> batched is {sp:.0f}x faster per point; max |dx| {agree:.1e} mm, "
              f"max rel. covariance diff {cov_agree:.1e}")
    target_ok = t_best < 1.0 and speedup >= 200
    print("TARGETS (< 1 s wall, >= 200x vs per-point loop (a)):",
          "MET" if target_ok else "NOT MET")
    sys.exit(0 if target_ok else 1)


if __name__ == "__main__":
    main()
