"""Simulation of wMPS / iGPS sessions with known truth (for tests, benchmarks, planning).

Everything is in mm and rad. Angle noise is Gaussian with a standard deviation that depends
on the region of the workspace and on the plane (a "sigma map"), as the paper argues: laser
intensity profile and working distance make each plane's noise vary over the volume.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from metrology.errors import DataError
from metrology.wmps.model import Transmitter, fan_plane, forward, rotation_from_angles
from metrology.wmps.orientation import ControlPoints, ScaleBars
from metrology.wmps.weights import ReferenceField

__all__ = [
    "CalibrationScenario",
    "PaperScenario",
    "RegionalSigma",
    "SmoothSigma",
    "calibration_scenario",
    "igps_planes",
    "make_transmitter",
    "paper_network",
    "paper_scenario",
    "ring_network",
    "simulate_scans",
]

SigmaLike = float | np.ndarray | Callable[[np.ndarray], np.ndarray]


def igps_planes(tilt: float = np.radians(30.0), azimuth_gap: float = np.radians(90.0),
                offsets: tuple[float, float] = (1.5, -1.0), flip: tuple[bool, bool] = (False,
                                                                                       False)
                ) -> np.ndarray:
    """Two iGPS-like fans (2, 4): tilts +tilt and -tilt, ``azimuth_gap`` apart on the head.

    offsets: each fan's distance (mm) from the rotation axis (d = -offset). flip: turn a fan to
    cover the opposite half plane (all four parameters negated).
    """
    P = np.array([fan_plane(tilt, 0.0, offsets[0]), fan_plane(-tilt, azimuth_gap, offsets[1])])
    for j in range(2):
        if flip[j]:
            P[j] = -P[j]
    return P


def make_transmitter(centre: Sequence[float], yaw: float, *, level: tuple[float, float] = (
        0.0, 0.0), planes: np.ndarray | None = None) -> Transmitter:
    """Transmitter with its head at ``centre`` (global, mm), heading ``yaw`` and small levelling
    errors ``level = (rx, ry)`` (rad): ``p = R (X - centre)`` with R = R_z R_y R_x (angles)."""
    P = igps_planes() if planes is None else np.asarray(planes, float)
    return Transmitter.from_centre(P, rotation_from_angles(level[0], level[1], yaw), centre)


def paper_network(rng: np.random.Generator | None = None, spacing: float = 4000.0,
                  height: float = 1500.0) -> list[Transmitter]:
    """Two transmitters ``spacing`` mm apart on tripods (the paper's experiment)."""
    rng = np.random.default_rng(0) if rng is None else rng
    out = []
    for x in (0.0, spacing):
        out.append(make_transmitter([x, 0.0, height + rng.uniform(-100, 100)],
                                    rng.uniform(0, 2 * np.pi),
                                    level=tuple(rng.normal(0, 2e-3, 2))))  # type: ignore[arg-type]
    return out


def ring_network(n: int = 4, rng: np.random.Generator | None = None, *,
                 centre: Sequence[float] = (3000.0, 3000.0), radius: float = 4000.0,
                 height: float = 1500.0) -> list[Transmitter]:
    """n transmitters on a circle around a workspace (heights +-300 mm, random yaw)."""
    rng = np.random.default_rng(0) if rng is None else rng
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n + rng.uniform(-0.2, 0.2)
        c = [centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a),
             height + rng.uniform(-300, 300)]
        out.append(make_transmitter(c, rng.uniform(0, 2 * np.pi),
                                    level=tuple(rng.normal(0, 2e-3, 2))))  # type: ignore[arg-type]
    return out


@dataclass(frozen=True)
class RegionalSigma:
    """Piecewise-constant sigma map: a point has the sigma (t, 2) of its nearest region centre."""

    centres: np.ndarray  # (r, 3) mm
    sigma: np.ndarray  # (r, t, 2) rad

    def __call__(self, X: np.ndarray) -> np.ndarray:
        d2 = ((np.asarray(X, float)[:, None] - self.centres[None]) ** 2).sum(-1)
        return self.sigma[np.argmin(d2, axis=1)]


@dataclass(frozen=True)
class SmoothSigma:
    """Smooth sigma map: Gaussian-kernel (length ``scale`` mm) blend of region variances."""

    centres: np.ndarray
    sigma: np.ndarray
    scale: float = 1500.0

    def __call__(self, X: np.ndarray) -> np.ndarray:
        d2 = ((np.asarray(X, float)[:, None] - self.centres[None]) ** 2).sum(-1)
        w = np.exp(-0.5 * d2 / self.scale**2) + 1e-12
        w /= w.sum(axis=1, keepdims=True)
        return np.sqrt(np.einsum("kr,rtj->ktj", w, self.sigma**2))


def _sigma_at(sigma: SigmaLike, X: np.ndarray, t: int) -> np.ndarray:
    if callable(sigma):
        s = np.asarray(sigma(X), float)
    else:
        s = np.asarray(sigma, float)
        s = s[None] if s.ndim == 2 else s
    return np.broadcast_to(s, (X.shape[0], t, 2))


def simulate_scans(transmitters: Sequence[Transmitter], X: np.ndarray, sigma: SigmaLike,
                   rng: np.random.Generator, n_scans: int | None = None, **coverage: float
                   ) -> np.ndarray:
    """Noisy scan angles of receivers at X (k, 3): (k, t, 2), or (k, n_scans, t, 2).

    sigma: rad, scalar / (t, 2) / (k, t, 2) / callable X -> (k, t, 2). ``coverage`` keywords
    go to :func:`~metrology.wmps.model.forward` (elevation_limit, max_range, min_range).
    """
    X = np.asarray(X, float)
    th = forward(transmitters, X, **coverage)
    s = _sigma_at(sigma, X, len(transmitters))
    if n_scans is None:
        return th + rng.normal(size=th.shape) * s
    noise = rng.normal(size=(X.shape[0], n_scans, *th.shape[1:])) * s[:, None]
    return th[:, None] + noise


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PaperScenario:
    """The paper's experiment: 2 transmitters, 3 reference receivers in 3 regions, test points.

    theta: (k, 2, 2) single scans of the test points; reference_scans: (3, s, 2, 2).
    """

    transmitters: list[Transmitter]
    sigma_map: RegionalSigma
    reference_positions: np.ndarray
    reference_scans: np.ndarray
    references: ReferenceField
    points: np.ndarray
    theta: np.ndarray
    point_region: np.ndarray


# per region (rows) and transmitter plane: angle sigma in microradians. Each region has a
# different best plane set: near transmitter 1 its planes are clean and transmitter 2's are
# noisy (long range, edge of the fan's intensity profile), and so on. The paper gives no
# per-plane figures; the contrast within a region (up to ~8x) is a modelling choice, and the
# gain of dynamic weighting grows with it (with 4 planes there is only 1 redundancy).
PAPER_SIGMA_URAD = np.array([
    [[6.0, 8.0], [25.0, 60.0]],   # region A, near transmitter 1
    [[25.0, 8.0], [8.0, 50.0]],   # region B, centre
    [[60.0, 25.0], [6.0, 9.0]],   # region C, near transmitter 2
])

def paper_scenario(rng: np.random.Generator, *, n_points: int = 5, n_scans: int = 50,
                   sigma_urad: np.ndarray = PAPER_SIGMA_URAD, spread: float = 600.0,
                   spacing: float = 4000.0) -> PaperScenario:
    """One random realisation of the paper-shaped setup (2 transmitters ``spacing`` mm apart).

    Regions A, B, C lie 2.5-4 m in front of the transmitters; the reference receiver of each
    region sits at its centre and is scanned ``n_scans`` times; ``n_points`` test points are
    spread (+- ``spread`` mm) around the region centres (cycling A, B, C, ...).
    """
    trs = paper_network(rng, spacing=spacing)
    centres = np.array([[0.15 * spacing, 3000.0, 900.0],
                        [0.50 * spacing, 3800.0, 1300.0],
                        [0.85 * spacing, 3000.0, 1700.0]])
    smap = RegionalSigma(centres, np.asarray(sigma_urad, float) * 1e-6)
    ref_scans = simulate_scans(trs, centres, smap, rng, n_scans=n_scans)
    refs = ReferenceField.from_scans(ref_scans, centres)
    region = np.arange(n_points) % 3
    pts = centres[region] + rng.uniform(-spread, spread, (n_points, 3)) * [1.0, 1.0, 0.5]
    # keep each test point in its own region (nearest centre)
    d2 = ((pts[:, None] - centres[None]) ** 2).sum(-1)
    region = np.argmin(d2, axis=1)
    theta = simulate_scans(trs, pts, smap, rng)
    return PaperScenario(transmitters=trs, sigma_map=smap, reference_positions=centres,
                         reference_scans=ref_scans, references=refs, points=pts, theta=theta,
                         point_region=region)


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationScenario:
    """Orientation-calibration session with truth.

    transmitters_true / transmitters_nominal (start values), receivers (n, 3) true positions,
    theta (n, t, 2), sigma (rad), control (ControlPoints with noisy coordinates) or None,
    scale_bars (ScaleBars) or None.
    """

    transmitters_true: list[Transmitter]
    transmitters_nominal: list[Transmitter]
    receivers: np.ndarray
    theta: np.ndarray
    sigma: float
    control: ControlPoints | None
    scale_bars: ScaleBars | None


def calibration_scenario(rng: np.random.Generator, *, n_transmitters: int = 4,
                         n_control: int = 12, n_free: int = 20, n_bars: int = 0,
                         bar_length: float = 1500.0, sigma: float = 1e-5,
                         sigma_control: float = 0.02, sigma_bar: float = 0.01,
                         rot_error: float = np.radians(0.5), pos_error: float = 30.0,
                         volume: tuple[Sequence[float], Sequence[float]] = (
                             (500.0, 500.0, 300.0), (5500.0, 5500.0, 2500.0))
                         ) -> CalibrationScenario:
    """Random calibration session: control points, free receivers and scale-bar placements.

    Nominal poses are the true ones perturbed by ``rot_error`` (rad, per axis sd) and
    ``pos_error`` (mm, per axis sd of the head centre). Control coordinates carry Gaussian
    noise ``sigma_control`` (mm); bar lengths are exact (the bar's sigma is its calibration).
    """
    if n_transmitters < 2:
        raise DataError("a calibration scenario needs >= 2 transmitters", field="n_transmitters")
    trs = ring_network(n_transmitters, rng)
    lo, hi = np.asarray(volume[0], float), np.asarray(volume[1], float)
    Xc = rng.uniform(lo, hi, (n_control, 3))
    Xf = rng.uniform(lo, hi, (n_free, 3))
    ends = []
    for _ in range(n_bars):
        c = rng.uniform(lo + bar_length / 2, hi - bar_length / 2)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        ends.append((c - 0.5 * bar_length * u, c + 0.5 * bar_length * u))
    Xb = np.array(ends).reshape(-1, 3) if n_bars else np.zeros((0, 3))
    X = np.vstack([Xc, Xf, Xb])
    theta = simulate_scans(trs, X, sigma, rng)
    control = None
    if n_control:
        control = ControlPoints(np.arange(n_control),
                                Xc + rng.normal(0, sigma_control, Xc.shape), sigma_control)
    bars = None
    if n_bars:
        first = n_control + n_free + 2 * np.arange(n_bars)
        bars = ScaleBars(first, first + 1, np.full(n_bars, bar_length), sigma_bar)
    nominal = []
    for tr in trs:
        dR = rotation_from_angles(*rng.normal(0, rot_error, 3))
        c = tr.centre + rng.normal(0, pos_error, 3)
        nominal.append(Transmitter.from_centre(tr.planes, dR @ tr.R, c))
    return CalibrationScenario(transmitters_true=trs, transmitters_nominal=nominal,
                               receivers=X, theta=theta, sigma=sigma, control=control,
                               scale_bars=bars)
