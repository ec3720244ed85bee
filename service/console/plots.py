"""The console's figure: drift between consecutive versions per station (inline SVG).

Input is :func:`service.registry.history.consecutive_drift`; lengths in mm. Each station
has its own colour *and* marker; a step whose drift test is significant is drawn as a
large filled marker and listed in the table beside the plot, so colour never carries the
verdict alone.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from service.reports.plots import WIDTH, to_svg

MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "h")
Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def drift_svg(drift: dict[str, Any]) -> str | None:
    """|change| of each station's position between consecutive versions, with 95 % error
    bars (1.96 u); None when there is no pair of versions to compare."""
    stations = [s for s in drift["stations"] if any(p["distance"] is not None
                                                    for p in s["steps"])]
    if not drift["pairs"] or not stations:
        return None
    labels = [f"v{p['from']}→v{p['to']}" for p in drift["pairs"]]
    index = {(p["from"], p["to"]): i for i, p in enumerate(drift["pairs"])}
    fig = Figure(figsize=(WIDTH, 3.4), layout="constrained")
    ax = fig.add_subplot()
    width = 0.7 / max(len(stations), 1)
    for k, st in enumerate(stations):
        steps = [p for p in st["steps"] if p["distance"] is not None]
        x = np.array([index[(p["from"], p["to"])] for p in steps], float)
        x += (k - (len(stations) - 1) / 2) * width
        d = np.array([p["distance"] for p in steps]) * 1e3  # mm -> µm
        u = np.array([p["u_distance"] or 0.0 for p in steps]) * 1e3 * Z95
        sig = np.array([p["significant"] for p in steps], bool)
        marker = MARKERS[k % len(MARKERS)]
        bars = ax.errorbar(x, d, yerr=u, fmt=marker, ms=4, capsize=2, lw=0.8,
                           mfc="white", label=st["station"])
        if sig.any():
            ax.plot(x[sig], d[sig], marker, ms=8, color=bars[0].get_color(),
                    markeredgecolor="black")
    ax.set_xticks(range(len(labels)), labels, rotation=30 if len(labels) > 6 else 0)
    ax.set_ylabel("|Δ position| (µm), bars 95 %")
    ax.set_xlabel("consecutive versions")
    ax.set_ylim(bottom=0)
    ax.set_xlim(-0.6, len(labels) - 0.4)
    fig.legend(title="station", loc="outside right upper", fontsize=7, title_fontsize=7,
               frameon=False)
    return to_svg(fig, "console-drift", "Drift per station between consecutive versions")
