"""The JSON report of a calibration version, including drift since the previous version.

One verdict per computation: a version created from a job carries that job's QA (verdict,
checks, tolerances; ``version["qa"]``), and its report is built from exactly those checks
plus the drift check, which only warns -- so the job report and the version report show the
same verdict. Versions stored without their job's QA (before verdicts were recorded) get
checks re-evaluated from the stored figures and a note saying so.

:func:`version_stations` reads station / transmitter-centre positions and sigmas from a
version (or a history item); :func:`drift_check` compares them with the previous version;
:func:`version_state` is the record's life-cycle state as reports print it.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

import numpy as np
from scipy import stats

from metrology.adjustment.coverage import (
    PROBABILITY,
    coverage_dof,
    coverage_factor,
    welch_satterthwaite,
)
from service.reports.checks.adjustment import (
    global_test_check,
    parameter_sigma_check,
    rejections_check,
    w_check,
)
from service.reports.checks.common import (
    arr,
    compare,
    fmt,
    jsonable,
    not_applicable,
    num,
    resolve_tolerances,
    station_index,
    verdict,
)
from service.reports.checks.tables import (
    parameter_table,
    stations_table,
    transmitter_centre_cov,
    transmitters_table,
    values_for,
)


def version_stations(v: Mapping[str, Any]) -> tuple[list[str], np.ndarray | None,
                                                    np.ndarray | None]:
    """(ids, positions (n, 3) mm, sigmas (n, 3) mm) of a version's stations / transmitter
    centres; accepts a version dict (parameters + covariance) or a history item with
    ``stations`` / ``sigmas`` (and optional ``station_ids``)."""
    if "stations" in v and "parameters" not in v:
        pos = arr(v.get("stations"), 2)
        sg = arr(v.get("sigmas"), 2)
        ids = list(v.get("station_ids") or [f"B{i + 1}" for i in range(len(pos or []))])
        return ids, pos, sg
    p = v.get("parameters") or {}
    cov = arr(v.get("covariance"), 2)
    names = list(v.get("parameter_names") or p.get("parameter_names") or [])
    if "transmitters" in p:
        ids = list(p.get("transmitter_ids") or [])
        cs, ss = [], []
        for i, tr in enumerate(p["transmitters"]):
            R, T = arr(tr.get("R"), 2), arr(tr.get("T"), 1)
            cs.append(-R.T @ T)
            if cov is not None and cov.shape[0] >= 6 * (i + 1):
                cc = transmitter_centre_cov(R, T, cov[6 * i:6 * i + 6, 6 * i:6 * i + 6])
                ss.append(np.sqrt(np.clip(np.diag(cc), 0, None)))
            else:
                ss.append(np.full(3, np.nan))
        return ids, np.array(cs) if cs else None, np.array(ss) if ss else None
    pos = arr(p.get("stations"), 2)
    ids = list(p.get("station_ids") or [f"B{i + 1}" for i in range(0 if pos is None
                                                                     else len(pos))])
    if pos is None:
        return ids, None, None
    sg = np.zeros_like(pos)
    if cov is not None and len(names) == cov.shape[0]:
        d = np.sqrt(np.clip(np.diag(cov), 0, None))
        for k, n in enumerate(names):
            si = station_index(n)
            if si and si[0] > 0:
                sg[si[0] - 1, si[1]] = d[k]
    return ids, pos, sg


def drift_check(version: Mapping[str, Any], history: Sequence[Mapping[str, Any]] | None,
           tol: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    if not history:
        return not_applicable("drift", "no earlier version to compare with",
                              comparison="<=", threshold=tol["max_en"]), None
    this_n = version.get("number")
    prev = [h for h in history if h.get("number") is not None and this_n is not None
            and h["number"] < this_n]
    if not prev:
        return not_applicable("drift", "no earlier version to compare with",
                              comparison="<=", threshold=tol["max_en"]), None
    p = max(prev, key=lambda h: h["number"])
    ids, pos, sg = version_stations(version)
    pids, ppos, psg = version_stations(p)
    if pos is None or ppos is None:
        return not_applicable("drift", "station positions missing in a version",
                              comparison="<=", threshold=tol["max_en"]), None
    # 95 % expanded uncertainty of the move along its direction: Student t at the
    # Welch-Satterthwaite dof of the two versions' s0^2-scaled variances (docs/DESIGN.md 5)
    f_this = coverage_dof(num(version.get("variance_factor")), num(version.get("dof")))
    f_prev = coverage_dof(num(p.get("variance_factor")), num(p.get("dof")))
    rows = []
    for i, sid in enumerate(ids):
        if sid not in pids:
            continue
        j = pids.index(sid)
        d = pos[i] - ppos[j]
        nd = float(np.linalg.norm(d))
        a2 = np.nan_to_num(sg[i]) ** 2 if sg is not None else np.zeros(3)
        b2 = np.nan_to_num(psg[j]) ** 2 if psg is not None else np.zeros(3)
        e = d / nd if nd > 0 else np.full(3, 1 / np.sqrt(3))
        ua2, ub2 = float(e**2 @ a2), float(e**2 @ b2)
        u = float(np.sqrt(ua2 + ub2))
        nu = welch_satterthwaite([ua2, ub2], [f_this, f_prev]) if u > 0 else np.inf
        k = coverage_factor(PROBABILITY, 1, nu)
        U = k * u
        rows.append({"station": sid, "dx": num(d[0]), "dy": num(d[1]), "dz": num(d[2]),
                     "drift": nd, "expanded_uncertainty": U if U > 0 else None,
                     "coverage_factor": k, "dof": num(nu),
                     "en": nd / U if U > 0 else None})
    ens = [r["en"] for r in rows if r["en"] is not None]
    table = {"id": "drift", "title": f"Change since version {p['number']}",
             "columns": [{"key": "station", "label": "Station"},
                         {"key": "dx", "label": "Δx", "unit": "mm"},
                         {"key": "dy", "label": "Δy", "unit": "mm"},
                         {"key": "dz", "label": "Δz", "unit": "mm"},
                         {"key": "drift", "label": "|Δ|", "unit": "mm"},
                         {"key": "expanded_uncertainty", "label": "U (95 %)", "unit": "mm"},
                         {"key": "coverage_factor", "label": "k"},
                         {"key": "en", "label": "|Δ| / U"}],
             "rows": rows, "total_rows": len(rows),
             "note": "Same datum assumed; datum-fixed coordinates have σ = 0."}
    worst = max(rows, key=lambda r: r["en"] or 0) if rows else None
    c = compare("drift", max(ens) if ens else None, tol["max_en"], what="largest |Δ|/U",
                fail_status="warn", plots=["drift"],
                details={"previous_version": p["number"],
                         "worst_station": worst["station"] if worst else None,
                         "max_drift": max((r["drift"] for r in rows), default=None)},
                missing_reason="no sigmas to judge the drift")
    if c["status"] == "warn":
        c["reason"] = (f"station {worst['station'] if worst else '?'} moved significantly "
                       f"since version {p['number']} (|Δ|/U = {fmt(c['value'])}); the new "
                       "version reflects the move")
    return c, table


def _recomputed_checks(version: Mapping[str, Any], tol: Mapping[str, Any], see: str,
                       kind: str, names: list[str], sig: np.ndarray | None) -> list[dict]:
    """Checks re-evaluated from a version's stored figures (versions without their QA)."""
    from service.kinds.registry import family_of

    rs = version.get("residual_stats") or {}
    checks = [not_applicable("convergence",
                             f"a version is stored from a finished adjustment; {see}")]
    checks.append(global_test_check(version.get("variance_factor"), version.get("dof"),
                                    tol["global_test_alpha"]))
    solver = version.get("solver") or {}
    alpha = num((solver.get("settings") or {}).get("alpha"))
    crit = num(rs.get("critical_value"))
    if crit is None and alpha:
        crit = float(stats.norm.ppf(1 - alpha / 2))
    checks.append(w_check({"max_standardised_residual": rs.get("max_standardised_residual"),
                            "critical_value": crit, "alpha": alpha}, tol, plots=()))
    checks.append(rejections_check({"rejected": [None] * int(rs.get("n_rejected") or 0)
                               if "n_rejected" in rs else None}, tol,
                              n_obs=rs.get("n_observations")))
    checks[-1]["plots"] = []
    wm = family_of(kind) == "wmps"
    sel = ((lambda n: ".T_" in n) if wm else (lambda n: (station_index(n) or (0, 0))[0] > 0))
    checks.append(parameter_sigma_check(names, sig, tol["max_parameter_sigma"], selector=sel,
                                         label="transmitter translation" if wm
                                         else "station coordinate"))
    checks.append(not_applicable("geometry", f"target geometry is not stored with a version; "
                                 f"{see}"))
    checks.append(not_applicable("monte_carlo", "Monte Carlo figures are not stored with a "
                                 f"version; {see}") if "mc_max_deviation" not in rs else
                  compare("monte_carlo", num(rs["mc_max_deviation"]), tol["mc_ratio_band"]))
    checks.append(not_applicable("reference_points", "a calibration version has no "
                                 "reference-point comparison"))
    return checks


def _iso(t: Any) -> str | None:
    if t is None:
        return None
    if isinstance(t, datetime):
        if t.tzinfo is None:
            t = t.replace(tzinfo=UTC)
        return t.astimezone(UTC).isoformat(timespec="seconds")
    return str(t)


def version_state(version: Mapping[str, Any], *, as_of: Any = None) -> dict[str, Any]:
    """The version record's life-cycle state as a report prints it
    (:class:`schemas.reports.VersionState`): status, approval, activation, overrides."""
    return {"status": version.get("status"), "state_sha256": version.get("state_sha256"),
            "qa_verdict": version.get("qa_verdict"),
            "created_by": version.get("created_by"), "created_at": _iso(version.get("created_at")),
            "approved_by": version.get("reviewed_by"),
            "approved_at": _iso(version.get("reviewed_at")),
            "meaning": version.get("review_meaning"),
            "approval_override": version.get("review_override"),
            "activated_by": version.get("activated_by"),
            "activated_at": _iso(version.get("activated_at")),
            "activation_override": version.get("activation_override"),
            "status_changed_by": version.get("status_changed_by"),
            "status_changed_at": _iso(version.get("status_changed_at")),
            "status_reason": version.get("status_reason"),
            "as_of": _iso(as_of or datetime.now(UTC))}


def build_version_report(version: Mapping[str, Any],
                         history: Sequence[Mapping[str, Any]] | None = None,
                         tolerances: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON report of a calibration version (stored fields + optional history).

    With ``version["qa"]`` (the producing job's verdict, checks and tolerances) the checks
    and tolerances are those; ``tolerances`` (the network's now) only fill tolerance keys
    the recorded QA lacks.
    """
    from service.kinds.registry import family_of, kind_title

    tol, notes = resolve_tolerances(tolerances)
    kind = version.get("kind") or "unknown"
    job = version.get("job_id")
    see = f"see the producing job's report ({job})" if job else "see the producing job's report"
    cov = arr(version.get("covariance"), 2)
    names = list(version.get("parameter_names") or [])
    sig = None if cov is None else np.sqrt(np.clip(np.diag(cov), 0, None))
    wm = family_of(kind) == "wmps"
    qa = version.get("qa") or {}
    if qa.get("checks"):
        tol = {**tol, **(qa.get("tolerances") or {})}
        notes = [f"Checks and tolerances are those of the producing job's QA report "
                 f"({job or 'job'}), recorded with the version when it was created: the job "
                 "report and this report show one verdict. The drift check compares with "
                 "earlier versions and only warns."]
        checks = copy.deepcopy(list(qa["checks"]))
    else:
        notes.append("This version was stored without its job's QA verdict: the checks are "
                     "re-evaluated from the stored figures, and approving or activating it "
                     "needs an override.")
        checks = _recomputed_checks(version, tol, see, kind, names, sig)
    dc, dt = drift_check(version, history, tol)
    checks.append(dc)
    p = version.get("parameters") or {}
    tables: list[dict] = []
    if wm:
        tables.append(transmitters_table(p.get("transmitters") or [],
                                         p.get("transmitter_ids") or [], cov,
                                         "Transmitter centres", None))
    else:
        tables.append(stations_table(p, sig, names))
    values = values_for(names, p, wm)
    tables.append(parameter_table(names, values, sig, None,
                                   unit_of=(lambda n: "rad" if ".rot_" in n else "mm") if wm
                                   else (lambda n: "mm")))
    if dt:
        tables.append(dt)
    hist_rows = []
    for h in sorted(history or [], key=lambda h: h.get("number") or 0):
        hist_rows.append({"number": h.get("number"),
                          "created_at": str(h.get("created_at")) if h.get("created_at")
                          else None, "variance_factor": num(h.get("variance_factor"))})
    if hist_rows:
        tables.append({"id": "history", "title": "Versions of this network",
                       "columns": [{"key": "number", "label": "Version"},
                                   {"key": "created_at", "label": "Created"},
                                   {"key": "variance_factor", "label": "s0²"}],
                       "rows": hist_rows, "total_rows": len(hist_rows),
                       "note": "This version's state is under 'Record state'; the others' "
                               "are in the registry (GET /v1/networks/{id}/versions)."})
    datum = version.get("datum")
    summary = {"network_id": version.get("network_id"), "number": version.get("number"),
               "qa_verdict": version.get("qa_verdict"), "kind": kind,
               "variance_factor": num(version.get("variance_factor")), "dof": version.get("dof"),
               "n_parameters": len(names),
               "datum": datum if isinstance(datum, str) else (datum or {}).get("description")
               or (datum or {}).get("type"),
               "content_sha256": version.get("content_sha256"),
               "n_versions_in_history": len(history or [])}
    return {"report_type": "calibration_version", "kind": kind,
            "title": f"Calibration version {version.get('number')} ({kind_title(kind)})",
            "verdict": verdict(checks), "checks": checks, "summary": jsonable(summary),
            "tables": jsonable(tables), "tolerances": tol, "notes": notes,
            "lifecycle": jsonable(version_state(version))}

