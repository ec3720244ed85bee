"""Report tables shared by job kinds and versions: stations, parameters, transmitter poses.

Also the two stored-calibration readers they rely on: :func:`values_for` (parameter values
from a stored calibration dict) and :func:`transmitter_centre_cov` (centre covariance of a
wMPS transmitter pose).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from service.reports.checks.common import arr, num, station_index


def stations_table(result: Mapping[str, Any], sig: np.ndarray | None, names: Sequence[str]
                    ) -> dict[str, Any]:
    st = arr(result.get("stations"), 2)
    ids = list(result.get("station_ids") or [])
    dp = arr(result.get("dead_paths"), 1)
    home = arr(result.get("home"), 1)
    sg: dict[tuple[int, int], float | None] = {}
    if sig is not None and sig.size == len(names):
        for k, n in enumerate(names):
            si = station_index(n)
            if si:
                sg[si] = num(sig[k])
    rows = []
    n = 0 if st is None else st.shape[0]
    for i in range(n):
        row: dict[str, Any] = {"station": ids[i] if i < len(ids) else f"B{i + 1}"}
        for c, ax in enumerate("xyz"):
            row[ax] = num(st[i, c])
            row["s" + ax] = sg.get((i + 1, c))
        row["dead_path"] = num(dp[i]) if dp is not None and i < dp.size else None
        rows.append(row)
    if home is not None and home.size == 3:
        row = {"station": "home P0", **{ax: num(home[c]) for c, ax in enumerate("xyz")},
               **{"s" + ax: sg.get((0, c)) for c, ax in enumerate("xyz")}, "dead_path": None}
        rows.append(row)
    return {"id": "stations", "title": "Stations and home point (datum frame)",
            "columns": [{"key": "station", "label": "Station"},
                        *({"key": ax, "label": ax, "unit": "mm"} for ax in "xyz"),
                        *({"key": "s" + ax, "label": "σ" + ax, "unit": "mm"} for ax in "xyz"),
                        {"key": "dead_path", "label": "Dead path", "unit": "mm"}],
            "rows": rows, "total_rows": len(rows),
            "note": "σ '–' = fixed by the datum (not estimated)."}


def parameter_table(names: Sequence[str], values: np.ndarray | None, sig: np.ndarray | None,
                     mc: Mapping[str, Any] | None, title: str = "System parameters",
                     unit_of=lambda n: "mm") -> dict[str, Any]:
    s_mc = arr((mc or {}).get("sigmas"), 1)
    ratio = arr((mc or {}).get("ratio"), 1)
    rows = []
    for k, n in enumerate(names):
        rows.append({"parameter": n,
                     "value": num(values[k]) if values is not None and k < values.size else None,
                     "sigma": num(sig[k]) if sig is not None and k < sig.size else None,
                     "unit": unit_of(n),
                     "sigma_mc": num(s_mc[k]) if s_mc is not None and k < s_mc.size else None,
                     "ratio": num(ratio[k]) if ratio is not None and k < ratio.size else None})
    cols = [{"key": "parameter", "label": "Parameter"}, {"key": "value", "label": "Value"},
            {"key": "sigma", "label": "σ (linearised)"}, {"key": "unit", "label": "Unit"}]
    if mc:
        cols += [{"key": "sigma_mc", "label": "σ (Monte Carlo)"},
                 {"key": "ratio", "label": "σ_MC / σ_lin"}]
    return {"id": "parameters", "title": title, "columns": cols, "rows": rows,
            "total_rows": len(rows), "note": None}


def values_for(names: Sequence[str], p: Mapping[str, Any], wmps: bool) -> np.ndarray | None:
    """Values of the named parameters from a stored calibration dict (mm / rad)."""
    if wmps:
        return None  # pose parameters are increments about the stored pose (zero at it)
    st, home = arr(p.get("stations"), 2), arr(p.get("home"), 1)
    if st is None:
        return None
    out = []
    for n in names:
        si = station_index(n)
        if si is None:
            out.append(np.nan)
        elif si[0] == 0:
            out.append(home[si[1]] if home is not None else np.nan)
        else:
            out.append(st[si[0] - 1, si[1]])
    return np.array(out)


_TRANSMITTER_COLUMNS = [{"key": "transmitter", "label": "Transmitter"},
                        {"key": "cx", "label": "centre x", "unit": "mm"},
                        {"key": "cy", "label": "centre y", "unit": "mm"},
                        {"key": "cz", "label": "centre z", "unit": "mm"},
                        {"key": "scx", "label": "σ cx", "unit": "mm"},
                        {"key": "scy", "label": "σ cy", "unit": "mm"},
                        {"key": "scz", "label": "σ cz", "unit": "mm"},
                        {"key": "s_T", "label": "max σ T", "unit": "mm"},
                        {"key": "s_rot", "label": "max σ rot", "unit": "µrad"}]


def transmitters_table(trs: Sequence[Mapping[str, Any]], ids: Sequence[str],
                       cov: np.ndarray | None, title: str, note: str | None
                       ) -> dict[str, Any]:
    """The table of transmitter centres c = -Rᵀ T (mm) with their sigmas from the pose
    covariance (rad, mm; 6 rows per transmitter)."""
    return {"id": "transmitters", "title": title,
            "columns": [dict(c) for c in _TRANSMITTER_COLUMNS],
            "rows": transmitter_rows(trs, ids, cov), "total_rows": len(trs), "note": note}


def transmitter_rows(trs: Sequence[Mapping[str, Any]], ids: Sequence[str],
                      cov: np.ndarray | None) -> list[dict[str, Any]]:
    rows = []
    for i, tr in enumerate(trs):
        R, T = arr(tr.get("R"), 2), arr(tr.get("T"), 1)
        c = -R.T @ T if R is not None and T is not None else np.full(3, np.nan)
        row: dict[str, Any] = {"transmitter": ids[i] if i < len(ids) else f"T{i + 1}",
                               "cx": num(c[0]), "cy": num(c[1]), "cz": num(c[2])}
        if cov is not None and cov.shape[0] >= 6 * (i + 1):
            s = np.sqrt(np.clip(np.diag(cov)[6 * i:6 * i + 6], 0, None))
            cc = transmitter_centre_cov(R, T, cov[6 * i:6 * i + 6, 6 * i:6 * i + 6])
            sc = np.sqrt(np.clip(np.diag(cc), 0, None)) if cc is not None else [None] * 3
            row.update({"s_rot": num(1e6 * float(np.max(s[:3]))),
                        "s_T": num(float(np.max(s[3:]))),
                        "scx": num(sc[0]), "scy": num(sc[1]), "scz": num(sc[2])})
        rows.append(row)
    return rows


def transmitter_centre_cov(R: np.ndarray | None, T: np.ndarray | None, C6: np.ndarray
                           ) -> np.ndarray | None:
    """Covariance (3, 3) mm² of the centre c = -Rᵀ T from the pose covariance (rad, mm).

    With R = Exp([δ]×) R̂ (the engine's left perturbation) and T = T̂ + dT:
    c = -R̂ᵀ Exp(-[δ]×) (T̂ + dT) ≈ ĉ + R̂ᵀ [δ]× T̂ - R̂ᵀ dT = ĉ - R̂ᵀ [T]× δ - R̂ᵀ dT,
    so J = [-R̂ᵀ [T]×, -R̂ᵀ] (tests/service/test_transmitter_centre.py checks it against
    finite differences of :meth:`metrology.wmps.model.Transmitter.perturbed`).
    """
    if R is None or T is None:
        return None
    Tx = np.array([[0, -T[2], T[1]], [T[2], 0, -T[0]], [-T[1], T[0], 0]])
    J = np.hstack([-R.T @ Tx, -R.T])
    return J @ C6 @ J.T

