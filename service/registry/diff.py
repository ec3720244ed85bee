"""Comparing two calibration versions: per-parameter changes and a drift test per station.

For two independent calibrations a and b of one network, the change of a parameter
``delta = p_b - p_a`` has the combined standard uncertainty ``u = sqrt(var_a + var_b)`` and
``z = delta / u``. Per station (a laser-tracker station's 3 coordinates, a wMPS
transmitter's 6 pose parameters) the movement vector ``d`` has covariance ``C_a + C_b`` (the
station's block of each version's covariance); under "the station did not move" the
Mahalanobis distance ``T = d^T (C_a + C_b)^-1 d`` follows chi^2(k), k = number of
components that are estimated (datum-fixed coordinates have zero variance and are left out).
A station is flagged when ``T > chi^2_{1-alpha'}(k)``.

Estimated variance factors: a version's covariance is usually s0^2-scaled, s0^2 estimated
with the adjustment's dof f (few, for a small network: 11 for the paper's layout), so
``C_a + C_b`` is itself an estimate. The tests then use ``T / k ~ F(k, nu)`` (and Student t
with nu for the z-scores), nu the multivariate Welch-Satterthwaite dof of ``C_a + C_b``
from the two versions' f, taken in the rank-k subspace the test uses (inf for an a-priori
covariance, which gives the chi^2 test above). With chi^2 and two versions of
f = 11 an unchanged network is flagged about twice as often as alpha says.

Family-wise choice: with ``correction="bonferroni"`` (default) ``alpha' = alpha / m`` over the
m stations tested, so the probability of flagging any station of an unchanged network is at
most alpha; ``correction="none"`` tests each station at alpha. The per-parameter z-scores
use the same correction over the parameters tested. A global test over all tested stations
uses the full joint covariance (cross-station correlations included).

Changes are expressed in each version's own datum (e.g. 3-2-1 on stations 1-2-3): a
moved datum station shows as an apparent movement of the others. The multilateration home
point P0 is a per-session target position, reported but not tested.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy import stats

from metrology.adjustment.coverage import welch_satterthwaite
from service.usecases.errors import Unprocessable

Correction = Literal["bonferroni", "none"]
_WMPS_POSE = ("rot_x", "rot_y", "rot_z", "T_x", "T_y", "T_z")
_XYZ_NAME = re.compile(r"^(?P<comp>[xyz])(?P<station>\d+)$")
_DOTTED = re.compile(r"^(?P<station>.+)\.(?P<comp>[^.]+)$")
_TINY = 1e-300


@dataclass
class Block:
    """One station (or transmitter) of a version: components, their values and where each
    sits in the version's covariance (None = fixed by the datum, zero variance)."""

    key: str
    components: list[str]
    names: list[str | None]
    columns: list[int | None]
    values: np.ndarray  # absolute values; NaN where a value is not meaningful (rotations)
    tested: bool = True
    rotation: np.ndarray | None = None  # wMPS: R (3x3), global -> transmitter


@dataclass
class Extracted:
    """A version reduced to station blocks over its covariance."""

    kind: str
    blocks: dict[str, Block]
    covariance: np.ndarray
    datum: dict[str, Any] = field(default_factory=dict)
    #: dof of the covariance's variance factor (inf: a-priori covariance, not estimated)
    dof: float = math.inf


def _col_map(names: list[str]) -> dict[str, int]:
    return {n: i for i, n in enumerate(names)}


def _multilateration(params: dict, names: list[str], cov: np.ndarray) -> dict[str, Block]:
    stations = np.asarray(params["stations"], float).reshape(-1, 3)
    n = stations.shape[0]
    ids = list(params.get("station_ids") or [f"B{i + 1}" for i in range(n)])
    cols = _col_map(names)
    blocks: dict[str, Block] = {}

    def block(key: str, number: int, values: np.ndarray, tested: bool) -> Block:
        nm = [f"{c}{number}" for c in "xyz"]
        return Block(key, ["x", "y", "z"], [x if x in cols else None for x in nm],
                     [cols.get(x) for x in nm], np.asarray(values, float), tested)

    for i in range(n):
        blocks[ids[i]] = block(ids[i], i + 1, stations[i], True)
    if params.get("home") is not None:
        blocks["home"] = block("home", 0, np.asarray(params["home"], float).reshape(3), False)
    return blocks


def _wmps(params: dict, names: list[str], cov: np.ndarray) -> dict[str, Block]:
    ids = list(params["transmitter_ids"])
    cols = _col_map(names)
    blocks: dict[str, Block] = {}
    for tid, tr in zip(ids, params["transmitters"], strict=True):
        nm = [f"{tid}.{p}" for p in _WMPS_POSE]
        values = np.concatenate([np.full(3, np.nan), np.asarray(tr["T"], float).reshape(3)])
        blocks[tid] = Block(tid, list(_WMPS_POSE), [x if x in cols else None for x in nm],
                            [cols.get(x) for x in nm], values,
                            rotation=np.asarray(tr["R"], float).reshape(3, 3))
    return blocks


def _generic(params: dict, names: list[str], cov: np.ndarray) -> dict[str, Block]:
    """Station blocks from parameter names alone: ``<station>.<comp>`` or ``x2``-style."""
    values = params.get("values")
    if isinstance(values, dict):
        vals = [values.get(n) for n in names]
    elif isinstance(values, list) and len(values) == len(names):
        vals = values
    else:
        raise Unprocessable("cannot extract parameter values from this version: expected "
                            "'stations', 'transmitters' or 'values' in its parameters",
                            field="parameters", reason="unsupported_version_layout")
    groups: dict[str, list[tuple[str, str, int, float]]] = {}
    for i, (n, x) in enumerate(zip(names, vals, strict=True)):
        m = _DOTTED.match(n) or _XYZ_NAME.match(n)
        st, comp = (m["station"], m["comp"]) if m else (n, "value")
        groups.setdefault(st, []).append((comp, n, i, np.nan if x is None else float(x)))
    return {st: Block(st, [g[0] for g in items], [g[1] for g in items], [g[2] for g in items],
                      np.array([g[3] for g in items], float))
            for st, items in groups.items()}


def extract(kind: str, parameters: dict, parameter_names: list[str], covariance: np.ndarray,
            datum: dict | None = None, dof: float = math.inf) -> Extracted:
    """Station blocks of a version (by its parameter layout, else by parameter names)."""
    cov = np.asarray(covariance, float)
    if cov.shape != (len(parameter_names),) * 2:
        raise Unprocessable(f"covariance shape {cov.shape} does not match "
                            f"{len(parameter_names)} parameter names", field="covariance",
                            reason="inconsistent_version")
    if "stations" in parameters:
        blocks = _multilateration(parameters, parameter_names, cov)
    elif "transmitters" in parameters and "transmitter_ids" in parameters:
        blocks = _wmps(parameters, parameter_names, cov)
    else:
        blocks = _generic(parameters, parameter_names, cov)
    return Extracted(kind, blocks, cov, dict(datum or {}), dof)


def _log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector of R (principal branch)."""
    c = max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))
    theta = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-12:
        return 0.5 * w
    if math.pi - theta < 1e-6:  # near pi: from the symmetric part
        axis = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        k = int(np.argmax(axis))
        axis[[i for i in range(3) if i != k]] *= np.sign(
            [R[k, i] + R[i, k] for i in range(3) if i != k])
        return theta * axis / np.linalg.norm(axis)
    return theta / (2.0 * math.sin(theta)) * w


def _delta(a: Block, b: Block) -> np.ndarray:
    d = b.values - a.values
    if a.rotation is not None and b.rotation is not None:
        # left perturbation: R_b = Exp(delta) R_a
        d[:3] = _log_so3(b.rotation @ a.rotation.T)
    return d


def _sub(cov: np.ndarray, columns: list[int | None]) -> np.ndarray:
    """Rows / columns of ``cov`` at ``columns``; None (datum-fixed) -> zero row / column."""
    k = len(columns)
    out = np.zeros((k, k))
    idx = [i for i, c in enumerate(columns) if c is not None]
    src = [columns[i] for i in idx]
    if idx:
        out[np.ix_(idx, idx)] = cov[np.ix_(src, src)]
    return out


def _mahalanobis(d: np.ndarray, Ca: np.ndarray, Cb: np.ndarray, fa: float = math.inf,
                 fb: float = math.inf) -> tuple[float, int, float]:
    """(T, k, nu) of the change d with covariance C = Ca + Cb: T = d^T C^+ d over the
    components with positive variance, k the rank of C there, and nu the multivariate
    Welch-Satterthwaite dof of C from the parts' dof, in the same rank-k subspace
    (W = V_k w_k^-1/2: nu = k / sum_i tr((W^T C_i W)^2) / f_i; inf when no part has a
    finite dof). A datum-deficient C (free network) is singular: its null space is left
    out of T, k and nu alike."""
    C = Ca + Cb
    free = np.diag(C) > _TINY
    if not free.any():
        return 0.0, 0, math.inf
    ix = np.ix_(free, free)
    w, V = np.linalg.eigh(C[ix])
    keep = w > w.max() * 1e-12
    W = V[:, keep] / np.sqrt(w[keep])
    y = W.T @ d[free]
    k = int(keep.sum())
    den = sum(float(np.sum((W.T @ Ci[ix] @ W) ** 2)) / f
              for Ci, f in ((Ca, fa), (Cb, fb)) if math.isfinite(f) and f > 0)
    return float(y @ y), k, (k / den if den > 0 else math.inf)


def _crit_t2(alpha: float, k: int, nu: float) -> float:
    """Critical value of T = d^T C^-1 d at level alpha: chi^2 (nu inf) or k F(k, nu)."""
    return float(stats.chi2.isf(alpha, k) if math.isinf(nu) else k * stats.f.isf(alpha, k, nu))


def _p_t2(t2: float, k: int, nu: float) -> float:
    return float(stats.chi2.sf(t2, k) if math.isinf(nu) else stats.f.sf(t2 / k, k, nu))


def _f(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def compare(a: Extracted, b: Extracted, *, alpha: float = 0.05,
            correction: Correction = "bonferroni", datum_tol: float = 1e-9) -> dict[str, Any]:
    """The change from version a to version b: parameters, stations, global test."""
    common = [k for k in a.blocks if k in b.blocks]
    only_a = [k for k in a.blocks if k not in b.blocks]
    only_b = [k for k in b.blocks if k not in a.blocks]
    # Tested: stations (not per-session points) with at least one estimated component
    # (datum-fixed coordinates are absent from the parameters or have zero variance).
    tested = [k for k in common if a.blocks[k].tested and b.blocks[k].tested
              and _estimated(a, a.blocks[k]) | _estimated(b, b.blocks[k])]
    m = max(len(tested), 1)
    alpha_station = alpha / m if correction == "bonferroni" else alpha
    n_params = sum(1 for k in tested for j in range(len(a.blocks[k].columns))
                   if _var(a.blocks[k], a, j) + _var(b.blocks[k], b, j) > _TINY)
    alpha_param = alpha / max(n_params, 1) if correction == "bonferroni" else alpha
    z_crit = float(stats.norm.isf(alpha_param / 2.0))
    fa, fb = a.dof, b.dof
    notes: list[str] = []

    parameters, stations = [], []
    joint_d, joint_cols_a, joint_cols_b = [], [], []
    for key in common:
        ba, bb = a.blocks[key], b.blocks[key]
        if ba.components != bb.components:
            notes.append(f"{key}: components differ between the versions; not compared")
            continue
        d = _delta(ba, bb)
        Ca, Cb = _sub(a.covariance, ba.columns), _sub(b.covariance, bb.columns)
        C = Ca + Cb
        u = np.sqrt(np.clip(np.diag(C), 0.0, None))
        for j, comp in enumerate(ba.components):
            z = d[j] / u[j] if u[j] > 0 else None
            nu_j = welch_satterthwaite([Ca[j, j], Cb[j, j]], [fa, fb]) if u[j] > 0 \
                else math.inf
            crit_j = z_crit if math.isinf(nu_j) else float(stats.t.isf(alpha_param / 2, nu_j))
            parameters.append({
                "station": key, "component": comp, "name": ba.names[j] or bb.names[j],
                "value_from": _f(ba.values[j]), "value_to": _f(bb.values[j]),
                "change": _f(d[j]), "u_from": math.sqrt(max(_var(ba, a, j), 0.0)),
                "u_to": math.sqrt(max(_var(bb, b, j), 0.0)), "u_change": _f(u[j]), "z": _f(z),
                "fixed": u[j] == 0.0, "dof_variance": _f(nu_j), "critical_value": crit_j,
                "significant": bool(z is not None and key in tested and abs(z) > crit_j),
            })
        fixed_moved = [ba.components[j] for j in range(len(d))
                       if u[j] == 0.0 and abs(d[j]) > datum_tol]
        if fixed_moved:
            notes.append(f"{key}: datum-fixed components {fixed_moved} differ between the "
                         "versions; the datums are not the same")
        t2, k, nu = _mahalanobis(d, Ca, Cb, fa, fb)
        crit = _crit_t2(alpha_station, k, nu) if k else None
        p = _p_t2(t2, k, nu) if k else None
        entry: dict[str, Any] = {
            "station": key, "tested": key in tested, "components": ba.components,
            "change": [_f(x) for x in d], "u_change": [_f(x) for x in u],
            "mahalanobis": t2, "dof": k, "dof_variance": _f(nu), "p_value": p,
            "critical_value": crit,
            "significant": bool(key in tested and k and t2 > crit),
        }
        if ba.components[-3:] in (["x", "y", "z"], ["T_x", "T_y", "T_z"]):
            entry.update(_distance(d[-3:], C[-3:, -3:]))
        stations.append(entry)
        if key in tested:
            joint_d.append(d)
            joint_cols_a.extend(ba.columns)
            joint_cols_b.extend(bb.columns)

    global_test = None
    if joint_d:
        dj = np.concatenate(joint_d)
        Cja, Cjb = _sub(a.covariance, joint_cols_a), _sub(b.covariance, joint_cols_b)
        t2, k, nu = _mahalanobis(dj, Cja, Cjb, fa, fb)
        if k:
            crit = _crit_t2(alpha, k, nu)
            global_test = {"statistic": t2, "dof": k, "dof_variance": _f(nu),
                           "critical_value": crit, "p_value": _p_t2(t2, k, nu),
                           "alpha": alpha, "significant": t2 > crit}
    if only_a or only_b:
        notes.append(f"stations only in the first version: {only_a}; only in the second: "
                     f"{only_b}")
    if a.datum.get("type") != b.datum.get("type"):
        notes.append(f"datum types differ ({a.datum.get('type')} vs {b.datum.get('type')}); "
                     "changes include the datum transformation")
    flagged = [s["station"] for s in stations if s["significant"]]
    return {
        "alpha": alpha, "correction": correction, "alpha_per_station": alpha_station,
        "alpha_per_parameter": alpha_param, "z_critical": z_crit,
        "stations_tested": len(tested), "flagged_stations": flagged,
        "drift_detected": bool(flagged), "global_test": global_test,
        "parameters": parameters, "stations": stations, "notes": notes,
    }


def _estimated(ex: Extracted, block: Block) -> bool:
    return any(c is not None and ex.covariance[c, c] > _TINY for c in block.columns)


def _var(block: Block, ex: Extracted, j: int) -> float:
    c = block.columns[j]
    return float(ex.covariance[c, c]) if c is not None else 0.0


def _distance(d: np.ndarray, C: np.ndarray) -> dict[str, float | None]:
    """|d| and its standard uncertainty along d: u^2 = d^T C d / |d|^2."""
    norm = float(np.linalg.norm(d))
    if norm > 0:
        u = math.sqrt(max(float(d @ C @ d) / norm**2, 0.0))
    else:
        u = math.sqrt(max(float(np.trace(C)) / 3.0, 0.0))
    return {"distance": norm, "u_distance": u}
