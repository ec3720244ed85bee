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
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from functools import lru_cache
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
        fit_layout(fig)
        fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    s = compact_svg(buf.getvalue())
    s = s.replace("<svg ", f'<svg id="plot-{pid}" data-plot="{pid}" role="img" '
                  f'aria-label="{escape(title)}" ', 1)
    head_end = s.index(">") + 1
    return s[:head_end] + f"<title>{escape(title)}</title>" + s[head_end:]


# --------------------------------------------------------------------------- compact SVG
_NS, _XLINK = "http://www.w3.org/2000/svg", "http://www.w3.org/1999/xlink"
_G, _PATH, _USE, _DEFS = (f"{{{_NS}}}{t}" for t in ("g", "path", "use", "defs"))
_HREF = f"{{{_XLINK}}}href"
_CONTAINERS = {_G, f"{{{_NS}}}svg"}
_D_TOKEN = re.compile(r"[MLQCz]|[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|\S")


def _style(s: str | None) -> dict[str, str]:
    out = {}
    for decl in (s or "").split(";"):
        k, _, v = decl.partition(":")
        if k.strip():
            out[k.strip()] = v.strip()
    return out


def _translate(d: str, dx: float, dy: float) -> str | None:
    """Path data ``d`` (matplotlib's absolute M/L/Q/C/z) moved by (dx, dy); None if ``d``
    uses anything else."""
    out, pair = [], []
    for tok in _D_TOKEN.findall(d):
        if tok in "MLQCz":
            if pair:
                return None
            out.append(tok)
            continue
        try:
            pair.append(float(tok))
        except ValueError:
            return None
        if len(pair) == 2:
            out.append(f"{pair[0] + dx:.6g} {pair[1] + dy:.6g}")
            pair = []
    return None if pair else " ".join(out)


def _flat(el) -> list:
    """``el``'s children with attribute-less (or id-only) groups dissolved, recursively."""
    out = []
    for ch in el:
        if ch.tag == _G and set(ch.attrib) <= {"id"}:
            out.extend(_flat(ch))
        else:
            out.append(ch)
    return out


def _merge_runs(kids: list, marks: dict) -> list:
    """Merge runs of sibling ``<use>`` markers (same marker, same style) into one path, and
    runs of sibling paths that differ only in their data (grid lines, bars, ticks)."""
    out: list = []
    for ch in kids:
        if ch.tag == _USE and set(ch.attrib) <= {_HREF, "x", "y", "style"}:
            ref = marks.get((ch.get(_HREF) or "").lstrip("#"))
            d = ref is not None and _translate(ref.get("d", ""), float(ch.get("x", 0)),
                                               float(ch.get("y", 0)))
            if d:
                # the marker's own style wins over what it inherits from the <use>
                st = {**_style(ch.get("style")), **_style(ref.get("style"))}
                ch = ET.Element(_PATH, {"d": d, "style": "; ".join(
                    f"{k}: {v}" for k, v in st.items())})
        prev = out[-1] if out else None
        if (ch.tag == _PATH and prev is not None and prev.tag == _PATH
                and "id" not in ch.attrib and "id" not in prev.attrib and not len(ch)
                and {k: v for k, v in ch.attrib.items() if k != "d"}
                == {k: v for k, v in prev.attrib.items() if k != "d"}):
            prev.set("d", prev.get("d", "") + " " + ch.get("d", ""))
            continue
        out.append(ch)
    return out


def _compact(el, marks: dict) -> None:
    for ch in el:
        if ch.tag in _CONTAINERS:
            _compact(ch, marks)
    if el.tag not in _CONTAINERS:
        return
    kids = _flat(el)
    if (el.get("id") or "").startswith("matplotlib.axis"):
        # grid lines (clipped paths) first, then tick marks, then labels: they never
        # overlap each other, so the order within an axis does not change the picture
        def rank(c) -> int:
            if c.tag == _PATH and c.get("clip-path"):
                return 0
            return 1 if c.tag in (_USE, _DEFS) else 2
        kids.sort(key=rank)
    kids = _merge_runs(kids, marks)
    el[:] = kids


def compact_svg(svg: str) -> str:
    """matplotlib's SVG with the same picture in fewer elements: no metadata, structural
    groups dissolved, runs of identical markers / grid lines / ticks / bars merged into
    single paths, whitespace between tags dropped. Text stays ``<text>``. Browsers and
    WeasyPrint pay per element (WeasyPrint ~0.5 ms each), so this is most of the PDF's
    drawing time."""
    svg = svg[svg.index("<svg"):]
    svg = re.sub(r"<metadata>.*?</metadata>\s*", "", svg, count=1, flags=re.S)
    svg = re.sub(r">\s+<", "><", svg)
    root = ET.fromstring(svg)
    marks = {p.get("id"): p for d in root.iter(_DEFS) for p in d.iter(_PATH) if p.get("id")}
    _compact(root, marks)
    used = {u.get(_HREF, "").lstrip("#") for u in root.iter(_USE)}
    for d in list(root.iter(_DEFS)):
        for p in [p for p in d if p.tag == _PATH and p.get("id") and p.get("id") not in used]:
            d.remove(p)
    for parent in root.iter():
        for d in [c for c in parent if c.tag == _DEFS and not len(c)]:
            parent.remove(d)
    out: list[str] = []
    _write(root, out, top=True)
    return "".join(out)


def _qname(name: str) -> str:
    if name.startswith(f"{{{_NS}}}"):
        return name[len(_NS) + 2:]
    if name.startswith(f"{{{_XLINK}}}"):
        return "xlink:" + name[len(_XLINK) + 2:]
    return name


def _write(el, out: list[str], top: bool = False) -> None:
    """Serialise (ElementTree's writer would need the global namespace-prefix map, which
    other libraries change)."""
    tag = _qname(el.tag)
    attrs = "".join(f' {_qname(k)}="{escape(v)}"' for k, v in el.attrib.items())
    if top:
        attrs += f' xmlns="{_NS}" xmlns:xlink="{_XLINK}"'
    text = escape(el.text, quote=False) if el.text else ""
    if len(el) or text:
        out.append(f"<{tag}{attrs}>{text}")
        for ch in el:
            _write(ch, out)
        out.append(f"</{tag}>")
    else:
        out.append(f"<{tag}{attrs}/>")
    if el.tail and not top:
        out.append(escape(el.tail, quote=False))


def new_figure(height: float, ncols: int = 1, width: float = WIDTH, **kw):
    """A figure of ``ncols`` axes in a row. No layout engine: :func:`to_svg` places the axes
    once with margins measured from their labels (:func:`fit_layout`), which costs a
    fraction of matplotlib's constrained / tight layout (they draw the figure to measure)."""
    with matplotlib.rc_context(RC):
        fig = Figure(figsize=(width, height), layout=None)
        axes = list(fig.subplots(1, ncols, squeeze=False, **kw)[0])
    fig._lvm_axes = axes  # the axes fit_layout places
    return fig, axes


def add_colorbar(fig: Figure, mappable, *, shrink: float, label: str):
    """A colourbar right of the figure's axes (placed by :func:`fit_layout`)."""
    cax = fig.add_axes((0.9, 0.1, 0.02, 0.8))
    cb = fig.colorbar(mappable, cax=cax, label=label)
    fig._lvm_cbar = (cax, shrink)
    return cb


# ----------------------------------------------------------------- layout without a layout engine
PAD = 3.0  # pt of white space around the outermost text
CBAR_WIDTH, CBAR_GAP = 10.0, 12.0  # pt


@lru_cache(maxsize=4096)
def _text_extent(text: str, size: float, weight: str, rotation: float) -> tuple[float, float]:
    """(width, height) in pt of a (possibly multi-line, rotated) label in DejaVu Sans."""
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import text_to_path

    fp = FontProperties(family=RC["font.family"], size=size, weight=weight)
    lines = text.split("\n")
    w = max(text_to_path.get_text_width_height_descent(ln, fp, ismath=False)[0]
            for ln in lines)
    h = size * 1.2 * len(lines)
    a = math.radians(rotation)
    c, s_ = abs(math.cos(a)), abs(math.sin(a))
    return w * c + h * s_, w * s_ + h * c


def _extent(t) -> tuple[float, float]:
    text = t.get_text()
    if not text or not t.get_visible():
        return 0.0, 0.0
    return _text_extent(text, float(t.get_fontsize()), str(t.get_fontweight()),
                        float(t.get_rotation()))


def _ticks_extent(axis) -> tuple[float, float]:
    """Largest (width, height) of an axis's tick labels as they will be drawn."""
    ws = [_extent(t) for t in axis.get_majorticklabels()]
    return (max(w for w, _ in ws), max(h for _, h in ws)) if ws else (0.0, 0.0)


def _needs(ax) -> tuple[float, float, float, float]:
    """Space (pt) ``ax`` needs outside its box: left, right, bottom, top."""
    tick = 7.0  # tick length 3.5 + pad 3.5 (matplotlib's defaults)
    wy, hy = _ticks_extent(ax.yaxis)
    wx, hx = _ticks_extent(ax.xaxis)
    left = (wy + tick if wy else 0.0) + (_extent(ax.yaxis.label)[0] + 4.0
                                         if ax.get_ylabel() else 0.0) + PAD
    bottom = (hx + tick if hx else 0.0) + (_extent(ax.xaxis.label)[1] + 4.0
                                           if ax.get_xlabel() else 0.0) + PAD
    off = ax.xaxis.get_offset_text()
    if off.get_text():
        bottom += _extent(off)[1]
    top = max(_extent(ax.title)[1] + 6.0, hy / 2) + PAD
    off = ax.yaxis.get_offset_text()
    if off.get_text():
        top += _extent(off)[1]
    right = max(wx / 2, PAD) + PAD  # the last x tick label is centred on the axis end
    return left, right, bottom, top


def _spill(ax, renderer) -> tuple[float, float, float, float]:
    """How far (pt) the texts and annotations inside ``ax`` reach beyond its box (only
    those anchored near an edge are measured: a cell label in a heat map cannot spill)."""
    if not ax.texts:
        return 0.0, 0.0, 0.0, 0.0
    k = 72.0 / ax.figure.dpi
    x0, y0, x1, y1 = ax.get_window_extent(renderer).extents * k
    near = 60.0  # pt
    out = [0.0, 0.0, 0.0, 0.0]
    for t in ax.texts:
        if not t.get_visible() or not t.get_text():
            continue
        px, py = t.get_transform().transform(t.get_position()) * k
        if x0 + near < px < x1 - near and y0 + near < py < y1 - near:
            continue
        if hasattr(t, "xy") and not t._check_xy(renderer):  # not drawn
            continue
        a, b, c, d = t.get_window_extent(renderer).extents * k
        out = [max(out[0], x0 - a), max(out[1], c - x1), max(out[2], y0 - b),
               max(out[3], d - y1)]
    return tuple(out)


def fit_layout(fig: Figure) -> None:
    """Place the axes of a :func:`new_figure` (and its colourbar) with margins measured from
    the tick labels, axis labels, titles and texts, without drawing the figure. Two passes:
    axes with an equal aspect ratio change their limits (and so their labels) once placed,
    and texts / titles wider than their axes are measured against the first placement."""
    axes = getattr(fig, "_lvm_axes", None)
    if not axes:
        return
    W, H = (float(v) * 72.0 for v in fig.get_size_inches())
    cbar = getattr(fig, "_lvm_cbar", None)
    sup = _extent(fig._suptitle)[1] + 6.0 if fig._suptitle is not None else 0.0
    w = W / len(axes)
    renderer = None
    spill = [(0.0, 0.0, 0.0, 0.0)] * len(axes)
    for npass in range(2):
        need = []
        for i, ax in enumerate(axes):
            left, right, bottom, top = _needs(ax)
            over = max(0.0, (_extent(ax.title)[0] - w) / 2)  # a title wider than its axes
            sl, sr, sb, st = spill[i]
            need.append((max(left, over + PAD, sl + PAD), max(right, over + PAD, sr + PAD),
                         max(bottom, sb + PAD), max(top, st + PAD)))
        bottom = max(n[2] for n in need)
        top = max(n[3] for n in need) + sup
        gaps = [need[i][1] + need[i + 1][0] for i in range(len(axes) - 1)]
        right = need[-1][1]
        if cbar is not None:
            cax, _shrink = cbar
            cw, _ = _ticks_extent(cax.yaxis)
            right = max(right, CBAR_GAP) + CBAR_WIDTH + cw + 7.0 + (
                _extent(cax.yaxis.label)[0] + 4.0 if cax.get_ylabel() else 0.0) + PAD
        w = max((W - need[0][0] - sum(gaps) - right) / len(axes), 10.0)
        h = max(H - bottom - top, 10.0)
        x = need[0][0]
        for i, ax in enumerate(axes):
            ax.set_position((x / W, bottom / H, w / W, h / H))
            x += w + (gaps[i] if i < len(gaps) else 0.0)
        if cbar is not None:
            cax, shrink = cbar
            x0 = x + max(need[-1][1], CBAR_GAP)
            ch = h * shrink
            cax.set_position((x0 / W, (bottom + (h - ch) / 2) / H, CBAR_WIDTH / W, ch / H))
        aspect = [ax for ax in axes if ax.get_aspect() != "auto"]
        for ax in aspect:
            ax.apply_aspect()
        if npass:
            break
        wide = any(_extent(ax.title)[0] > w for ax in axes)
        texts = any(ax.texts for ax in axes)
        if not (aspect or wide or texts):
            break  # nothing in the first placement changes what the axes need
        if texts:
            renderer = fig._get_renderer()  # text metrics only, no drawing
            spill = [_spill(ax, renderer) for ax in axes]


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
        add_colorbar(fig, sc, shrink=0.8, label=value_label)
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
    add_colorbar(fig, im, shrink=0.85, label="correlation coefficient")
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
        add_colorbar(fig, cf, shrink=0.85, label="PDOP (dimensionless, clipped at 6)")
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
               label="U (95 %)", zorder=3)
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
    95 % expanded uncertainty bars. ``disp``/``unc`` shape (versions, stations)."""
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


def warm_up() -> None:
    """Draw a small figure once: matplotlib's font lookup, text metrics and SVG backend are
    loaded on first use (about a second in a new process); see ``service.reports.pdf``."""
    plot_convergence([{"iteration": 0, "cost": 10.0, "step_norm": None},
                      {"iteration": 1, "cost": 1.0, "step_norm": 0.1}], title="warm-up")


def svg_ids(html: str) -> list[str]:
    """Ids of the report SVGs in a page (``plot-<id>`` -> ``<id>``)."""
    return re.findall(r'<svg id="plot-([a-z_]+)"', html)
