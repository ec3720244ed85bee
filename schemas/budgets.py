"""Input limits and work budgets of session uploads (documented in ``docs/limits.md``).

Everything here is checked when a session is uploaded, so an upload that one worker could
not finish well inside the job time limit is refused at once (422, nothing stored) instead
of holding a worker for the whole ``job_time_limit_s``:

* **structure** of every JSON text (the body, the multipart ``session`` part):
  :func:`json_structure_error` - nesting depth at most :data:`MAX_DEPTH`, at most
  :data:`MAX_KEYS` keys in one object - before any JSON parser or pydantic sees it;
* **error lists**: at most :data:`MAX_ERRORS` errors are listed in a problem's
  ``errors[]``, then one entry ``more_errors`` with the count of the rest;
* **table sizes** per kind (:data:`LIMITS`: targets, points, receivers, cells) - reasons
  ``too_many_targets``, ``too_many_points``, ``too_many_receivers``, ``too_many_cells``;
* **work budgets** per job kind (:data:`LIMITS`): the counts that drive a job's time and
  memory (readings, Monte Carlo trials, low-redundancy targets, grid points x layouts, ...)
  - reason ``work_budget_exceeded``.

The limits come from ``bench/bench_budgets.py`` (figures in ``bench/README.md``): the
largest accepted upload of each kind, with the worst content the benchmark found (gross
errors for data snooping to remove, masking errors for the joint target tests), finishes
in about a tenth of the default 600 s job time limit with a peak below 1 GB.

Pure functions and constants; no pydantic models here (``schemas.sessions`` raises the
errors from its validators), so both the schemas and the API import it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: deepest nesting of arrays / objects in a JSON text (a session needs 7)
MAX_DEPTH = 64
#: most keys in one JSON object (the largest model has 12 fields)
MAX_KEYS = 256
#: errors listed in one problem's ``errors[]``; the rest are counted in a last entry
MAX_ERRORS = 100
#: readings / coordinates / scan-angle cells in one session, any kind
MAX_CELLS = 2_000_000
#: bound of every coordinate, length and step, in the session's length units
MAX_COORDINATE = 1e9


@dataclass(frozen=True)
class SelfCalLimits:
    """``multilateration.selfcal``.

    * ``max_targets``: rows of ``data.lengths`` (plain size, checked before the cells).
    * ``max_readings``: relative + absolute readings. The worst content is data that no
      start explains (about 10 % gross errors): the engine then tries 84 start values in
      batches (time and memory ~ readings, ~0.15 MB per reading) after data snooping has
      removed up to 10 % of the readings one at a time, each a re-solve (~ readings
      squared).
    * ``max_readings_without_nominal``: the same when a station has no nominal position:
      the engine then always searches start values (multistart), and with such data that
      search is the costliest route measured.
    * ``max_trial_readings``: Monte Carlo trials x readings (the batched trials hold
      ~125 bytes per reading and trial).
    * ``max_joint_targets``: with ``reject_outliers``, targets of local redundancy 1 (4
      readings: every target of a 4-station network) are tested jointly, as sets
      (swamping / masking): memory ~ their number squared for one gross error, cubed for
      several. Counted: the targets with 4 readings plus those data snooping's removals
      (at most 10 % of the readings) could bring down to 4 (:func:`joint_targets`).
    """

    max_targets: int
    max_readings: int
    max_readings_without_nominal: int
    max_trial_readings: int
    max_joint_targets: int


@dataclass(frozen=True)
class MeasureLimits:
    """``multilateration.measure``: points (rows) and readings (trilateration ~ readings)."""

    max_points: int
    max_readings: int


@dataclass(frozen=True)
class PlanLimits:
    """``multilateration.plan``: targets (the predicted covariance of the network is dense
    in the targets' unknowns) and grid points x layouts (a PDOP map per layout)."""

    max_targets: int
    max_grid_points: int


@dataclass(frozen=True)
class WmpsLimits:
    """``wmps.orientation`` / ``wmps.measure``: receivers and plane observations (receivers
    x transmitters x 2; repeated scans are averaged into one). The orientation's bundle
    adjustment and its data snooping (up to 10 % of the observations removed one at a time,
    each a new adjustment) grow with the observations squared; positioning is linear."""

    max_receivers: int
    max_readings: int


LIMITS = {
    "multilateration.selfcal": SelfCalLimits(max_targets=1_000, max_readings=3_000,
                                             max_readings_without_nominal=2_000,
                                             max_trial_readings=4_000_000,
                                             max_joint_targets=300),
    "multilateration.measure": MeasureLimits(max_points=150_000, max_readings=1_200_000),
    "multilateration.plan": PlanLimits(max_targets=20_000, max_grid_points=1_000_000),
    "wmps.orientation": WmpsLimits(max_receivers=3_000, max_readings=6_000),
    "wmps.measure": WmpsLimits(max_receivers=30_000, max_readings=240_000),
}


# --- JSON structure ------------------------------------------------------------------------

_KEEP = b'[]{}:"'
_NOT_STRUCTURAL = bytes(sorted(set(range(256)) - set(_KEEP)))
_STEP = np.zeros(256, np.int32)
_STEP[[ord("["), ord("{")]] = 1
_STEP[[ord("]"), ord("}")]] = -1


def json_structure(raw: bytes) -> tuple[int, int]:
    """(deepest nesting, most keys in one object) of a JSON text, without parsing it.

    Escapes are dropped (backslashes occur only in strings), then only brackets, colons
    and quotes are kept, and what lies between a quote and the next is string content:
    linear in the text (bytes.replace / translate and a few numpy passes, tens of
    milliseconds for the largest body), no recursion whatever the nesting. Meant for
    texts that are then parsed; for invalid JSON the figures are approximate (the parser
    reports it).
    """
    text = raw.replace(b"\\\\", b"").replace(b'\\"', b"").translate(None, _NOT_STRUCTURAL)
    chars = np.frombuffer(text, np.uint8)
    quote = chars == ord('"')
    if quote.any():
        inside = np.cumsum(quote, dtype=np.uint8) & 1  # parity survives the wrap-around
        chars = chars[(inside == 0) & ~quote]
    if chars.size == 0:
        return 0, 0
    depth = np.cumsum(_STEP[chars], dtype=np.int32)  # depth after each character
    deepest = int(depth.max())
    colon = chars == ord(":")
    if not colon.any():
        return deepest, 0
    # a key's object is the last object opened at the same depth before it: order the
    # openings and colons by (depth, position) and number the openings
    ev = np.flatnonzero(colon | (chars == ord("{")))
    ev = ev[np.lexsort((ev, depth[ev]))]
    opening = chars[ev] == ord("{")
    owner = np.cumsum(opening) - 1
    keys = owner[~opening]
    keys = keys[keys >= 0]
    return deepest, int(np.bincount(keys).max()) if keys.size else 0


def json_structure_error(raw: bytes, field: str) -> dict[str, str] | None:
    """The problem error of a JSON text nested too deep or with too many keys, else None."""
    deepest, keys = json_structure(raw)
    if deepest > MAX_DEPTH:
        return {"field": field, "reason": "too_deep",
                "message": f"JSON nested {deepest} levels deep; at most {MAX_DEPTH} are "
                           "accepted (a session needs 7)"}
    if keys > MAX_KEYS:
        return {"field": field, "reason": "too_many_keys",
                "message": f"a JSON object with {keys} keys; at most {MAX_KEYS} are accepted"}
    return None


def more_errors(rest: int) -> dict[str, str]:
    """The last entry of a capped error list."""
    return {"field": "body", "reason": "more_errors",
            "message": f"{rest:,} more error{'s' if rest != 1 else ''} not listed (the first "
                       f"{MAX_ERRORS} are); fix these and upload again"}


# --- counts of a session (what drives a job's cost) ----------------------------------------


def _seen(rows) -> int:
    """Non-null entries of a readings table (rows of cells, or rows of pairs)."""
    total = 0
    for row in rows:
        for v in row:
            if isinstance(v, (tuple, list)):
                total += sum(x is not None for x in v)
            else:
                total += v is not None
    return total


def joint_targets(readings_per_target: list[int], readings: int) -> tuple[int, int]:
    """(targets with exactly 4 readings, targets data snooping could bring down to 4).

    Data snooping removes at most ``max(1, int(0.1 * readings))`` readings (the engine's
    default ``max_rejections``); a target with k > 4 readings needs k - 4 of them to reach
    local redundancy 1. The second figure is the most targets such removals can reach
    (the cheapest first)."""
    low = sum(k == 4 for k in readings_per_target)
    budget = max(1, int(0.1 * readings))
    extra = 0
    for surplus in sorted(k - 4 for k in readings_per_target if k > 4):
        if surplus > budget:
            break
        budget -= surplus
        extra += 1
    return low, extra


def work_of(kind: str, data) -> dict[str, float]:
    """The counts of a validated session's ``data`` that its limits are stated in; ``work``
    is the one that drives the kind's cost (the benchmark fits its cost model on it)."""
    if kind == "multilateration.selfcal":
        readings = _seen(data.lengths) + (_seen(data.absolute) if data.absolute else 0)
        trials = data.options.monte_carlo_trials
        per = [sum(v is not None for v in row) for row in data.lengths]
        if data.absolute:
            per = [k + sum(v is not None for v in row) for k, row in zip(per, data.absolute,
                                                                          strict=True)]
        low, extra = joint_targets(per, readings)
        return {"work": readings, "targets": len(data.lengths), "readings": readings,
                "trial_readings": trials * readings,
                "joint_targets": (low + extra) if data.options.reject_outliers else 0}
    if kind == "multilateration.measure":
        return {"work": len(data.lengths), "points": len(data.lengths),
                "readings": _seen(data.lengths)}
    if kind == "multilateration.plan":
        layouts = 1 + len(data.alternatives)
        grid = data.volume.grid_points if data.volume is not None else 11 ** 3
        return {"work": grid * layouts, "targets": len(data.targets), "layouts": layouts,
                "grid_points": grid * layouts}
    if kind in ("wmps.orientation", "wmps.measure"):
        planes = sum(2 * len(r.angles if getattr(r, "scans", None) is None else r.scans[0])
                     for r in data.receivers)
        return {"work": planes if kind == "wmps.orientation" else len(data.receivers),
                "receivers": len(data.receivers), "plane_observations": planes}
    return {"work": 0}
