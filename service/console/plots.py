"""The console's figure: drift between consecutive versions per station (inline SVG).

Input is :func:`service.registry.history.consecutive_drift`. The plot shows each step's
drift test itself, sqrt(T / T_crit) (T the Mahalanobis statistic of the change, T_crit its
critical value at the step's k components and Welch-Satterthwaite dof), so a point above
the line at 1 is exactly a step the table calls DRIFT; |change| in mm with its uncertainty
is in the table. Each station has its own colour *and* marker; a significant step is drawn
as a large filled marker, so colour never carries the verdict alone.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from service.reports.plots import WIDTH, to_svg

MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "h")


def drift_svg(drift: dict[str, Any]) -> str | None:
    """Each station's drift test between consecutive versions as the ratio
    sqrt(T / T_crit) (1 = the critical value: above it the step is significant, exactly as
    the table decides); None when there is no pair of versions to compare."""
    stations = [s for s in drift["stations"]
                if any(p["critical_value"] for p in s["steps"])]
    if not drift["pairs"] or not stations:
        return None
    labels = [f"v{p['from']}→v{p['to']}" for p in drift["pairs"]]
    index = {(p["from"], p["to"]): i for i, p in enumerate(drift["pairs"])}
    fig = Figure(figsize=(WIDTH, 3.4), layout="constrained")
    ax = fig.add_subplot()
    width = 0.6 / max(len(stations), 1)
    top = 1.0
    for k, st in enumerate(stations):
        steps = [p for p in st["steps"] if p["critical_value"]]
        x = np.array([index[(p["from"], p["to"])] for p in steps], float)
        x += (k - (len(stations) - 1) / 2) * width
        ratio = np.sqrt([p["mahalanobis"] / p["critical_value"] for p in steps])
        sig = np.array([p["significant"] for p in steps], bool)
        marker = MARKERS[k % len(MARKERS)]
        label = st["station"] if not st["station"].startswith("_") else "\u200b" + st["station"]
        line = ax.plot(x, ratio, marker, ms=5, mfc="white", label=label)[0]
        if sig.any():
            ax.plot(x[sig], ratio[sig], marker, ms=9, color=line.get_color(),
                    markeredgecolor="black")
        top = max(top, float(ratio.max()))
    ax.axhline(1.0, color="black", lw=0.9, ls="--")
    ax.text(len(labels) - 0.45, 1.0, "critical value ", ha="right", va="bottom", fontsize=7)
    ax.set_xticks(range(len(labels)), labels, rotation=30 if len(labels) > 6 else 0)
    ax.set_xlim(-0.6, len(labels) - 0.4)
    ax.set_ylim(0, top * 1.12)
    ax.set_ylabel("drift test √(T² / T²crit)")
    ax.set_xlabel("consecutive versions")
    fig.legend(title="station", loc="outside right upper", fontsize=7, title_fontsize=7,
               frameon=False)
    return to_svg(fig, "console-drift", "Drift test per station between consecutive versions")
