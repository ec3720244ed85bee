"""The report's figures: matplotlib (Agg, no pyplot state) -> standalone SVG strings.

Each ``plot_*`` function takes plain arrays (lengths mm, angles rad; plots label µm / µrad
where that reads better) and returns an SVG string whose root element carries
``id="plot-<id>"``, ``data-plot="<id>"`` and a ``<title>``, ready to inline in HTML. Text
stays text (``svg.fonttype = none``), so the PDF is searchable; ids inside each SVG are salted
with the plot id so several figures can share one HTML page.
"""

from __future__ import annotations

import io
import math
import re
import textwrap
from collections.abc import Sequence
from html import escape

import matplotlib

matplotlib.use("Agg")

import numpy as np
from matplotlib.colors import TwoSlopeNorm
from matplotlib.figure import Figure
from matplotlib.ticker import (
    FuncFormatter,
    LogLocator,
    MaxNLocator,
    NullFormatter,
    NullLocator,
)

from service.reports.checks import pdop_values

#: Largest number of points drawn in a scatter plot; more are subsampled (said in the caption).
MAX_PLOT_POINTS = 4000
WIDTH = 7.2  # in, fits A4 portrait with 18 mm margins
#: Scatter layers with more markers than this are embedded as a bitmap inside the SVG (axes,
#: labels and text stay vector), which keeps large reports small and the PDF fast.
RASTER_ABOVE = 600

RC = {"svg.fonttype": "none", "font.size": 8.5, "axes.titlesize": 9.5, "axes.labelsize": 8.5,
      "legend.fontsize": 7.5, "xtick.labelsize": 7.5, "ytick.labelsize": 7.5,
      "font.family": "DejaVu Sans", "axes.grid": True, "grid.alpha": 0.3,
      "savefig.dpi": 150, "image.interpolation": "nearest"}
STATION_COLOR = "#c0392b"
POINT_CMAP = "viridis"


def subsample(n: int, limit: int = MAX_PLOT_POINTS) -> np.ndarray:
    """Indices of at most ``limit`` of ``n`` items, evenly spaced (deterministic)."""
    if n <= limit:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, limit).round().astype(int))


def to_svg(fig: Figure, pid: str, title: str) -> str:
    """Serialise ``fig`` to an inline SVG element with id ``plot-<pid>`` and a title."""
    buf = io.StringIO()
    with matplotlib.rc_context({**RC, "svg.hashsalt": pid}):
        fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    s = buf.getvalue()
    s = s[s.index("<svg"):]
    s = re.sub(r"<metadata>.*?</metadata>\s*", "", s, count=1, flags=re.S)
    s = s.replace("<svg ", f'<svg id="plot-{pid}" data-plot="{pid}" role="img" '
                  f'aria-label="{escape(title)}" ', 1)
    head_end = s.index(">") + 1
    return s[:head_end] + f"<title>{escape(title)}</title>" + s[head_end:]


def new_figure(height: float, ncols: int = 1, width: float = WIDTH, **kw):
    with matplotlib.rc_context(RC):
        fig = Figure(figsize=(width, height), layout="constrained")
        axes = fig.subplots(1, ncols, squeeze=False, **kw)[0]
    return fig, list(axes)


def _rc(func):
    """Run a plot function with the report's rc settings."""
    def wrapper(*a, **k):
        with matplotlib.rc_context(RC):
            return func(*a, **k)
    wrapper.__name__ = func.__name__
    wrapper.__doc__ = func.__doc__
    return wrapper


_SUP = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _pow10(v: float, _pos: int | None = None) -> str:
    """Log-axis tick label '10⁻³' as plain text (mathtext is slow and not needed)."""
    if v <= 0 or not math.isfinite(v):
        return ""
    e = math.log10(v)
    if abs(e - round(e)) > 1e-6:
        return f"{v:.0e}"
    return "10" + str(round(e)).translate(_SUP)


# --------------------------------------------------------------------------- layout
@_rc
def plot_layout(stations: np.ndarray, station_ids: Sequence[str], points: np.ndarray | None,
                values: np.ndarray | None, *, value_label: str = "PDOP",
                station_label: str = "station", point_label: str = "targets",
                home: np.ndarray | None = None, refs: np.ndarray | None = None,
                ref_ids: Sequence[str] | None = None, title: str = "Layout") -> str:
    """Plan (x-y) and elevation (x-z) of stations (mm) and points coloured by ``values``."""
    fig, (a1, a2) = new_figure(3.6, 2)
    sc = None
    for ax, (i, j), name in ((a1, (0, 1), "Plan"), (a2, (0, 2), "Elevation")):
        if points is not None and len(points):
            if values is not None and np.isfinite(values).any():
                v = np.where(np.isfinite(values), values, np.nan)
                sc = ax.scatter(points[:, i], points[:, j], c=v, s=9, cmap=POINT_CMAP,
                                label=point_label, zorder=2, linewidths=0,
                                rasterized=len(points) > RASTER_ABOVE)
            else:
                ax.scatter(points[:, i], points[:, j], s=9, color="#2e86c1",
                           label=point_label, zorder=2, linewidths=0,
                           rasterized=len(points) > RASTER_ABOVE)
        if refs is not None and len(refs):
            ax.scatter(refs[:, i], refs[:, j], marker="s", s=36, facecolors="none",
                       edgecolors="#7d3c98", linewidths=1.2, label="reference points",
                       zorder=3)
            for k, p in enumerate(refs[:12]):
                if ref_ids:
                    ax.annotate(str(ref_ids[k]), (p[i], p[j]), xytext=(3, -9),
                                textcoords="offset points", fontsize=6.5, color="#7d3c98")
        ax.scatter(stations[:, i], stations[:, j], marker="^", s=60, color=STATION_COLOR,
                   label=station_label + "s", zorder=4, edgecolors="black", linewidths=0.5)
        for k, p in enumerate(stations):
            ax.annotate(str(station_ids[k]) if k < len(station_ids) else str(k + 1),
                        (p[i], p[j]), xytext=(4, 4), textcoords="offset points", fontsize=7.5,
                        color=STATION_COLOR, fontweight="bold")
        if home is not None and np.isfinite(home).all():
            ax.scatter([home[i]], [home[j]], marker="*", s=90, color="#f39c12",
                       edgecolors="black", linewidths=0.5, label="home P0", zorder=5)
        ax.set_xlabel(f"{'xyz'[i]} / mm")
        ax.set_ylabel(f"{'xyz'[j]} / mm")
        ax.set_title(f"{name} ({'xyz'[i]}–{'xyz'[j]})")
        ax.set_aspect("equal", adjustable="datalim")
    a1.legend(loc="best", framealpha=0.8)
    if sc is not None:
        fig.colorbar(sc, ax=[a1, a2], shrink=0.8, label=value_label)
    return to_svg(fig, "layout", title)


# --------------------------------------------------------------------------- residuals
@_rc
def plot_residuals(v: np.ndarray, w: np.ndarray | None, labels: Sequence[str], *,
                   critical: float | None, rejected: np.ndarray | None = None,
                   scale: float = 1e3, unit: str = "µm", what: str = "station",
                   title: str = "Residuals") -> str:
    """Residuals v (rows = observations, cols = ``labels``) scaled to ``unit`` and Baarda's w
    per column with ±critical value; rejected observations (bool, same shape) marked red."""
    ncols = 2 if w is not None else 1
    fig, axes = new_figure(3.0, ncols)
    rng = np.random.default_rng(0)
    n = v.shape[1]
    for ax, data, ylab in ((axes[0], v * scale, f"residual v / {unit}"),
                           *(((axes[1], w, "standardised residual w"),) if w is not None
                             else ())):
        for c in range(n):
            col = data[:, c]
            ok = np.isfinite(col)
            x = c + rng.uniform(-0.18, 0.18, ok.sum())
            ax.scatter(x, col[ok], s=7, color="#2e86c1", alpha=0.7, linewidths=0,
                       rasterized=v.shape[0] > RASTER_ABOVE)
            if rejected is not None:
                rj = rejected[:, c] & ok
                if rj.any():
                    ax.scatter(np.full(rj.sum(), c), col[rj], marker="x", s=30,
                               color=STATION_COLOR, zorder=3)
        if data is w and critical:
            for sgn in (1, -1):
                ax.axhline(sgn * critical, color=STATION_COLOR, ls="--", lw=1)
            top = max(critical, float(np.nanmax(np.abs(w))) if np.isfinite(w).any() else 0)
            ax.set_ylim(-1.3 * top, 1.3 * top)
            ax.text(n - 0.45, critical, f"±{critical:.2f} critical ", va="bottom", ha="right",
                    fontsize=7, color=STATION_COLOR)
        ax.axhline(0, color="black", lw=0.6)
        ax.set_xticks(range(n), [str(s) for s in labels], rotation=0 if n <= 12 else 90)
        ax.set_xlim(-0.6, n - 0.4)
        ax.set_xlabel(what)
        ax.set_ylabel(ylab)
    axes[0].set_title(f"Residuals per {what}")
    if w is not None:
        axes[1].set_title(f"Standardised residuals per {what}")
    return to_svg(fig, "residuals", title)


@_rc
def plot_histogram(w: np.ndarray, *, critical: float | None = None,
                   title: str = "Histogram of standardised residuals") -> str:
    """Histogram (density) of standardised residuals with the N(0, 1) curve."""
    fig, (ax,) = new_figure(2.8, width=WIDTH * 0.62)
    w = w[np.isfinite(w)]
    lim = max(4.0, float(np.max(np.abs(w))) * 1.05 if w.size else 4.0, (critical or 0) * 1.1)
    bins = max(8, min(60, int(np.sqrt(max(w.size, 1))) * 2))
    ax.hist(w, bins=bins, range=(-lim, lim), density=True, color="#85c1e9", edgecolor="white",
            label=f"w ({w.size} observations)")
    x = np.linspace(-lim, lim, 300)
    ax.plot(x, np.exp(-0.5 * x * x) / math.sqrt(2 * math.pi), color="black", lw=1.2,
            label="N(0, 1)")
    if critical:
        for sgn in (1, -1):
            ax.axvline(sgn * critical, color=STATION_COLOR, ls="--", lw=1)
    ax.set_xlabel("standardised residual w (dimensionless)")
    ax.set_ylabel("probability density")
    ax.set_title(title)
    ax.legend(loc="upper right")
    return to_svg(fig, "histogram", title)


# --------------------------------------------------------------------------- parameters
@_rc
def plot_sigmas(names: Sequence[str], sigmas: np.ndarray, *, limit: float | None,
                mc: np.ndarray | None = None, scale: float = 1e3, unit: str = "µm",
                title: str = "Parameter standard deviations") -> str:
    """Bars of parameter sigmas (mm -> ``unit``), optional Monte Carlo sigmas and tolerance."""
    p = len(names)
    fig, (ax,) = new_figure(2.9 if p <= 30 else 3.6)
    x = np.arange(p)
    wbar = 0.4 if mc is not None else 0.7
    ax.bar(x - (wbar / 2 if mc is not None else 0), sigmas * scale, width=wbar,
           color="#2e86c1", label="linearised σ")
    if mc is not None:
        ax.bar(x + wbar / 2, mc * scale, width=wbar, color="#f5b041", label="Monte Carlo σ")
    if limit:
        ax.axhline(limit * scale, color=STATION_COLOR, ls="--", lw=1,
                   label=f"tolerance {limit * scale:g} {unit}")
    ax.set_xticks(x, list(names), rotation=0 if p <= 14 else 90)
    ax.set_xlabel("parameter")
    ax.set_ylabel(f"σ / {unit}")
    ax.set_title(title)
    ax.legend(loc="upper left", ncols=3)
    ax.margins(y=0.15)
    return to_svg(fig, "sigmas", title)


@_rc
def plot_correlation(names: Sequence[str], corr: np.ndarray,
                     title: str = "Parameter correlations") -> str:
    """Heat map of the correlation matrix (dimensionless, −1 … 1)."""
    p = len(names)
    size = 3.4 if p <= 16 else 5.0
    fig, (ax,) = new_figure(size, width=size + 1.1)
    im = ax.imshow(corr, cmap="RdBu_r", norm=TwoSlopeNorm(0, -1, 1))
    ax.grid(False)
    if p <= 40:
        ax.set_xticks(range(p), list(names), rotation=90)
        ax.set_yticks(range(p), list(names))
    if p <= 12:
        for i in range(p):
            for j in range(p):
                if np.isfinite(corr[i, j]):
                    ax.text(j, i, f"{corr[i, j]:.2f}", ha="center", va="center", fontsize=5.5,
                            color="white" if abs(corr[i, j]) > 0.6 else "black")
    ax.set_xlabel("parameter")
    ax.set_ylabel("parameter")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, shrink=0.85, label="correlation coefficient")
    return to_svg(fig, "correlation", title)


# --------------------------------------------------------------------------- geometry
@_rc
def plot_pdop_map(stations: np.ndarray, lo: np.ndarray, hi: np.ndarray, *,
                  zone_threshold: float | None, tolerance: float | None,
                  centre: np.ndarray | None = None, points: np.ndarray | None = None,
                  n: int = 70, title: str = "PDOP map") -> str:
    """Two PDOP slices (x-y at z = centre_z, x-z at y = centre_y) of the box [lo, hi] mm,
    with the zone contour PDOP = ``zone_threshold`` and the tolerance contour."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = (lo + hi) / 2 if centre is None else np.asarray(centre, float)
    fig, axes = new_figure(3.5, 2)
    cf = None
    for ax, (i, j), k in ((axes[0], (0, 1), 2), (axes[1], (0, 2), 1)):
        gi, gj = np.linspace(lo[i], hi[i], n), np.linspace(lo[j], hi[j], n)
        A, B = np.meshgrid(gi, gj, indexing="xy")
        P = np.zeros((*A.shape, 3))
        P[..., i], P[..., j], P[..., k] = A, B, c[k]
        V = pdop_values(P, stations)
        Vc = np.clip(np.where(np.isfinite(V), V, np.nan), None, 6.0)
        levels = np.linspace(np.nanmin(Vc), max(np.nanmax(Vc), np.nanmin(Vc) + 1e-6), 14)
        cf = ax.contourf(A, B, Vc, levels=levels, cmap="viridis_r")
        cf.set_rasterized(True)
        if zone_threshold and np.nanmin(V) <= zone_threshold <= np.nanmax(V):
            cs = ax.contour(A, B, V, levels=[zone_threshold], colors="white", linewidths=1.6)
            ax.clabel(cs, fmt=lambda _v: f"zone {zone_threshold:g}", fontsize=6.5)
        if tolerance and np.nanmin(V) <= tolerance <= np.nanmax(V):
            cs = ax.contour(A, B, V, levels=[tolerance], colors=STATION_COLOR,
                            linewidths=1.2, linestyles="--")
            ax.clabel(cs, fmt=lambda _v: f"tol. {tolerance:g}", fontsize=6.5)
        if points is not None and len(points):
            ax.scatter(points[:, i], points[:, j], s=4, color="white", edgecolors="black",
                       linewidths=0.3, alpha=0.8, rasterized=len(points) > RASTER_ABOVE)
        ax.scatter(stations[:, i], stations[:, j], marker="^", s=40, color=STATION_COLOR,
                   edgecolors="black", linewidths=0.5, clip_on=True)
        ax.set_xlim(lo[i], hi[i])
        ax.set_ylim(lo[j], hi[j])
        ax.set_xlabel(f"{'xyz'[i]} / mm")
        ax.set_ylabel(f"{'xyz'[j]} / mm")
        ax.set_title(f"{'xyz'[i]}–{'xyz'[j]} slice at {'xyz'[k]} = {c[k]:.0f} mm")
        ax.set_aspect("equal", adjustable="box")
        ax.grid(False)
    if cf is not None:
        fig.colorbar(cf, ax=axes, shrink=0.85, label="PDOP (dimensionless, clipped at 6)")
    return to_svg(fig, "pdop_map", title)


@_rc
def plot_geometry(values: np.ndarray, *, limit: float | None, label: str = "PDOP",
                  title: str = "Geometry over the points", point_label: str = "point") -> str:
    """PDOP (or geometry figure) per point (bars, ≤ 200 points) or their histogram."""
    v = values[np.isfinite(values)]
    fig, (ax,) = new_figure(2.6, width=WIDTH * 0.8)
    if values.size <= 200:
        colors = ["#2e86c1" if not limit or (np.isfinite(x) and x <= limit) else STATION_COLOR
                  for x in values]
        ax.bar(np.arange(values.size), np.where(np.isfinite(values), values, 0), color=colors)
        ax.set_xlabel(f"{point_label} (row)")
        ax.xaxis.set_major_locator(MaxNLocator(10, integer=True))
        ax.set_ylabel(label)
    else:
        ax.hist(v, bins=50, color="#85c1e9", edgecolor="white")
        ax.set_xlabel(f"{label} (dimensionless)")
        ax.set_ylabel(f"number of {point_label}s")
    if limit:
        (ax.axhline if values.size <= 200 else ax.axvline)(limit, color=STATION_COLOR, ls="--",
                                                           lw=1, label=f"tolerance {limit:g}")
        ax.legend(loc="upper right")
    ax.set_title(title)
    return to_svg(fig, "geometry", title)


# --------------------------------------------------------------------------- layouts
@_rc
def plot_layout_comparison(layouts: Sequence[str], param_names: Sequence[str] | None,
                           param_sigmas: np.ndarray | None, target_rms: np.ndarray,
                           target_max: np.ndarray, zone_percent: np.ndarray,
                           title: str = "Layouts side by side") -> str:
    """Planned layouts side by side: left, the predicted sigma of each system parameter per
    layout (grouped bars, µm; only when the layouts share their parameters); right, the
    targets' predicted 3-D sigma (RMS bar, max tick, µm) with the share of the working
    volume in the optimal zone annotated."""
    k = len(layouts)
    both = param_sigmas is not None and param_names is not None
    fig, axes = new_figure(3.2, 2 if both else 1)
    colors = matplotlib.colormaps["tab10"](np.arange(k) % 10)
    if both:
        ax = axes[0]
        p = len(param_names)
        x = np.arange(p)
        wbar = 0.8 / k
        for j in range(k):
            ax.bar(x - 0.4 + wbar * (j + 0.5), param_sigmas[j] * 1e3, width=wbar,
                   color=colors[j], label=layouts[j])
        ax.set_xticks(x, list(param_names), rotation=0 if p <= 14 else 90)
        ax.set_xlabel("parameter")
        ax.set_ylabel("predicted σ / µm")
        ax.set_title("System parameters")
        ax.legend(loc="upper left", fontsize=6.5)
        ax.margins(y=0.2)
    ax = axes[-1]
    x = np.arange(k)
    ax.bar(x, target_rms * 1e3, color=colors, label="RMS")
    ax.plot(x, target_max * 1e3, "k_", ms=18, mew=1.5, label="max")
    for j in range(k):
        if np.isfinite(zone_percent[j]):
            ax.annotate(f"zone {zone_percent[j]:.3g} %", (x[j], target_max[j] * 1e3),
                        textcoords="offset points", xytext=(0, 4), ha="center", fontsize=6.5)
    ax.set_xticks(x, [textwrap.fill(str(n), 16) for n in layouts], fontsize=6.5,
                  rotation=0 if k <= 4 else 30, ha="center" if k <= 4 else "right")
    ax.set_ylabel("target σ₃D / µm")
    ax.set_title("Targets (3-D)")
    ax.legend(loc="lower right", fontsize=6.5)
    ax.margins(y=0.2)
    fig.suptitle(title)
    return to_svg(fig, "layout_comparison", title)


# --------------------------------------------------------------------------- convergence
@_rc
def plot_convergence(history: Sequence[dict], title: str = "Convergence") -> str:
    """Cost vᵀWv (dimensionless) and largest step (mm) per iteration, log scale."""
    it = np.array([h.get("iteration", k) for k, h in enumerate(history)], float)
    cost = np.array([np.nan if h.get("cost") is None else h["cost"] for h in history], float)
    step = np.array([np.nan if h.get("step_norm") is None else h["step_norm"] for h in history],
                    float)
    fig, (a1, a2) = new_figure(2.6, 2)
    ms = 3 if it.size <= 60 else 0
    a1.semilogy(it, np.where(cost > 0, cost, np.nan), marker="o", ms=ms, color="#2e86c1")
    a1.set_xlabel("iteration")
    a1.set_ylabel("cost vᵀWv (dimensionless)")
    a1.set_title("Cost")
    a2.semilogy(it, np.where(step > 0, step, np.nan), marker="o", ms=ms, color="#f39c12")
    for ax in (a1, a2):
        ax.yaxis.set_major_locator(LogLocator(numticks=6))
        ax.yaxis.set_major_formatter(FuncFormatter(_pow10))
        ax.yaxis.set_minor_locator(NullLocator())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.xaxis.set_major_locator(MaxNLocator(8, integer=True))
    a2.set_xlabel("iteration")
    a2.set_ylabel("largest step / mm")
    a2.set_title("Step size")
    return to_svg(fig, "convergence", title)


# --------------------------------------------------------------------------- wMPS, references
@_rc
def plot_weights(region_ids: Sequence[str], plane_labels: Sequence[str], sigma: np.ndarray,
                 counts: Sequence[int] | None = None,
                 title: str = "Angle noise and weights per region") -> str:
    """Grouped bars of the angle sigma (rad -> µrad) per region and plane; w = 1/σ²."""
    r, m = sigma.shape
    fig, (ax,) = new_figure(2.9)
    width = 0.8 / max(m, 1)
    for j in range(m):
        ax.bar(np.arange(r) + (j - (m - 1) / 2) * width, sigma[:, j] * 1e6, width=width,
               label=plane_labels[j])
    lab = [f"{rid}" + (f"\n({counts[k]} pts)" if counts is not None else "")
           for k, rid in enumerate(region_ids)]
    ax.set_xticks(range(r), lab)
    ax.set_xlabel("region (reference receiver)")
    ax.set_ylabel("σθ / µrad   (weight w = 1/σθ²)")
    ax.set_title(title)
    ax.legend(ncols=min(m, 4), loc="upper left", title="transmitter / plane", fontsize=6.5)
    ax.margins(y=0.2)
    return to_svg(fig, "weights", title)


@_rc
def plot_reference(ids: Sequence[str], err: np.ndarray, U: np.ndarray, en: np.ndarray, *,
                   limit: float | None, title: str = "Errors at reference points") -> str:
    """|error| and expanded uncertainty U (mm -> µm) per reference point, E_n annotated."""
    k = len(ids)
    fig, (ax,) = new_figure(2.8, width=min(WIDTH, 3.0 + 0.35 * k))
    x = np.arange(k)
    colors = ["#2e86c1" if not limit or (np.isfinite(e) and e <= limit) else STATION_COLOR
              for e in en]
    ax.bar(x, err * 1e3, width=0.55, color=colors, label="|error|")
    ax.scatter(x, U * 1e3, marker="_", s=300, color="black", linewidths=2,
               label="U (k = 2)", zorder=3)
    for i in range(k):
        if np.isfinite(en[i]):
            top = np.nanmax([err[i], U[i]]) * 1e3
            ax.annotate(f"E_n {en[i]:.2f}", (x[i], top), xytext=(0, 4),
                        textcoords="offset points", ha="center", fontsize=6.5)
    ax.set_xticks(x, [str(i) for i in ids], rotation=0 if k <= 10 else 90)
    ax.set_xlabel("reference point")
    ax.set_ylabel("length / µm")
    ax.set_title(title)
    ax.legend(loc="upper left")
    ax.margins(y=0.2)
    return to_svg(fig, "reference", title)


@_rc
def plot_drift(numbers: Sequence[int], ids: Sequence[str], disp: np.ndarray, unc: np.ndarray,
               ref_number: int, title: str = "Drift per station") -> str:
    """Displacement |B(v) − B(ref)| (mm -> µm) per station over version numbers, with
    expanded (k = 2) uncertainty bars. ``disp``/``unc`` shape (versions, stations)."""
    fig, (ax,) = new_figure(2.9)
    x = np.asarray(numbers, float)
    nst = disp.shape[1]
    off = np.linspace(-0.12, 0.12, nst) if nst > 1 else np.zeros(1)
    for s in range(nst):
        ax.errorbar(x + off[s], disp[:, s] * 1e3, yerr=unc[:, s] * 1e3, marker="o", ms=4,
                    capsize=2, lw=1, label=str(ids[s]))
    ax.set_xticks(list(numbers))
    ax.set_xlabel("calibration version")
    ax.set_ylabel(f"|ΔB| from version {ref_number} / µm")
    ax.set_title(title)
    ax.legend(ncols=min(nst, 6), loc="upper left", title="station / transmitter", fontsize=6.5)
    ax.margins(y=0.2)
    return to_svg(fig, "drift", title)


def svg_ids(html: str) -> list[str]:
    """Ids of the report SVGs in a page (``plot-<id>`` -> ``<id>``)."""
    return re.findall(r'<svg id="plot-([a-z_]+)"', html)
