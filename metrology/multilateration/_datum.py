"""Expressing a self-calibration solution (computed in the 321 frame) in its datum.

* "321": the solution as computed; B1 = 0, B2 on +x, B3 in the xy plane;
* "free": rigidly fitted to the nominal layout (if given) and the cofactors recomputed
  under 6 inner constraints (minimum trace over the stations).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from metrology.adjustment.schur import schur_covariance
from metrology.multilateration._problem import Problem
from metrology.multilateration._stats import Stats
from metrology.multilateration.model import Model, inner_constraints, pack, rigid_fit, unpack


@dataclass(frozen=True)
class InDatum:
    """A solution in its datum: q (3n + 3,), targets (m, 3), cofactors of the estimated
    parameters ``q[pcols]`` (Qss) and of the active targets (Qtt), datum description."""

    q: np.ndarray
    T: np.ndarray
    Qss: np.ndarray
    Qtt: np.ndarray
    pcols: np.ndarray
    datum: dict[str, Any]


def express_in_datum(prob: Problem, q: np.ndarray, T: np.ndarray, w: np.ndarray,
                     active: np.ndarray, st: Stats, datum_type: str, R: np.ndarray,
                     t: np.ndarray, nominal: np.ndarray | None, reflected: bool) -> InDatum:
    """The 321 solution (q, T) with statistics ``st`` in datum ``datum_type``.

    R, t: the rigid transformation from the input frame (of ``nominal``) to the 321 frame.
    """
    n = prob.n
    cols = prob.cols
    if datum_type == "321":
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
                 "from_input_frame": {"rotation": R.tolist(), "translation": t.tolist()}}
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
    return InDatum(qo, To, Qss, Qtt_a, pcols, datum)  # datum: plain JSON-able values
