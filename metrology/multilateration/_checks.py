"""Solvability checks of a self-calibration: counting and geometry.

* :func:`check_counts` - enough readings for the unknowns (under-determined networks);
* :func:`check_start_condition`, :func:`raise_if_singular_start` - singular target blocks or
  an ill-conditioned reduced normal matrix at the start values;
* :func:`check_final_condition`, :func:`raise_if_degenerate` - a solution that is degenerate
  (coplanar stations, ill-conditioned) at the estimate.

Every failure is a :class:`~metrology.errors.DataError` or
:class:`~metrology.errors.GeometryError`.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.linalg import lapack

from metrology.adjustment.schur import condition_number, normal_blocks, reduce_normal
from metrology.errors import DataError, GeometryError
from metrology.multilateration._problem import Problem
from metrology.multilateration._stats import Stats
from metrology.multilateration.model import Model, out_of_plane_spread, pack, unpack

if TYPE_CHECKING:
    from metrology.multilateration.selfcal import SelfCalOptions


_dposv = lapack.dposv


@lru_cache(maxsize=16)
def _eye(p: int) -> np.ndarray:
    e = np.eye(p)
    e.flags.writeable = False
    return e


def min_targets(n: int) -> int:
    return math.ceil((3 * n - 3) / (n - 3))


def check_counts(valid: np.ndarray, n: int, active: np.ndarray, n_slots: int) -> None:
    m_act = int(active.sum())
    n_obs = int(valid[active].sum())
    unknowns = 3 * m_act + 3 * n - 3
    if n_obs < unknowns:
        missing = int(active.sum() * n_slots - n_obs)
        extra = f" ({missing} readings missing)" if missing else ""
        raise DataError(
            f"under-determined: {n_obs} readings{extra} for {unknowns} unknowns "
            f"(3 x {m_act} targets + {3 * n - 3} system parameters); {n} stations need at "
            f"least {min_targets(n)} targets with complete readings, got {m_act}",
            field="lengths", reason="under_determined")


def check_start_condition(prob: Problem, w: np.ndarray, S: np.ndarray, H: np.ndarray,
                           T: np.ndarray, opts: SelfCalOptions, at: str = "start values"
                           ) -> None:
    model = Model(prob.y, prob.n, prob.absolute, np.zeros(3 * prob.n + 3), prob.cols)
    q = pack(S, H)
    r, Jt, Js = model(q[prob.cols], T)
    Nred, *_ = reduce_normal(normal_blocks(r, w, Jt, Js))
    raise_if_singular_start(Nred, np.array([np.all(np.isfinite(Nred))]), opts, at)


def raise_if_singular_start(Nred: np.ndarray, regular: np.ndarray, opts: SelfCalOptions,
                             at: str = "start values") -> None:
    """GeometryError if a target block is singular or the reduced normal matrix is
    ill-conditioned (Jacobi-scaled condition number >= ``opts.max_condition``)."""
    if not (regular.all() and np.all(np.isfinite(Nred))):
        raise GeometryError(f"a target's 3x3 normal block is singular at the {at} "
                            "(its stations are coplanar or it sits on a station)",
                            field="lengths", reason="singular_target")
    # cheap screen first: the Jacobi-scaled matrix has trace p, so its condition number
    # is at most p * trace(scaled inverse) = p * sum_i N_ii (N^-1)_ii; the eigenvalues
    # are computed only when that bound reaches the limit
    p = Nred.shape[0]
    _c, Q, info = _dposv(Nred, _eye(p))
    if info == 0 and p * float(np.diagonal(Nred) @ np.diagonal(Q)) < opts.max_condition:
        return
    cond = condition_number(Nred)
    if not cond < opts.max_condition:
        raise GeometryError(
            f"the normal matrix is singular at the {at} (condition number {cond:.3g} > "
            f"{opts.max_condition:.3g}): the stations are (nearly) coplanar or the targets do "
            "not span the volume", field="nominal", reason="ill_conditioned")


def check_final_condition(prob: Problem, w: np.ndarray, q: np.ndarray, T: np.ndarray,
                           st: Stats, opts: SelfCalOptions, Nred: np.ndarray | None) -> None:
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
        raise_if_degenerate(prob, w, q, T, opts, "the solve converged to an ill-conditioned "
                             "solution", Nred=Nred if np.all(np.isfinite(Nred)) else None,
                             failed=False)


def raise_if_degenerate(prob: Problem, w: np.ndarray, q: np.ndarray, T: np.ndarray,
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


def check_nominal(nominal: Any, n: int, coplanar_tolerance: float) -> np.ndarray:
    """The nominal layout as a float (n, 3) array; DataError if it is not finite (n, 3),
    GeometryError if its out-of-plane spread is at most ``coplanar_tolerance`` x extent."""
    nom = np.asarray(nominal, float)
    if nom.shape != (n, 3) or not np.all(np.isfinite(nom)):
        raise DataError(f"nominal must be a finite ({n}, 3) array, got shape {nom.shape}",
                        field="nominal", reason="bad_shape")
    spread, extent = out_of_plane_spread(nom)
    if spread <= coplanar_tolerance * extent:
        raise GeometryError(
            f"stations are coplanar (out-of-plane spread {spread:.3g} mm over an extent "
            f"of {extent:.4g} mm): a self-calibration needs non-coplanar stations",
            field="nominal", reason="coplanar_stations")
    return nom
