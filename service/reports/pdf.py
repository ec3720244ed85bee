"""HTML -> PDF with WeasyPrint (the same HTML the browser shows; print CSS in report.css).

The PDF is rendered from the browser's HTML with one change: each inline figure
(``<svg id="plot-…">``) becomes an ``<img>`` of the very same SVG document (a data URI).
WeasyPrint then draws it as an image, text still as text (the PDF stays searchable), but
the figure's elements are no longer part of the HTML tree, so the CSS cascade runs over
the report's few hundred HTML elements instead of those plus every SVG element (it was
half of the PDF's time; see bench/README.md, "Reports").

:func:`warm_up` pays the one-off costs of a process (WeasyPrint and fontTools imports,
fontconfig / Pango font loading, the user-agent stylesheet, matplotlib's font cache) so
that a worker's first report is not slower than the next ones.
"""

from __future__ import annotations

import base64
import gc
import logging
import os
import re
from html import escape
from pathlib import Path

log = logging.getLogger(__name__)

_INLINE_SVG = re.compile(r'<svg id="plot-[a-z_]+".*?</svg>', re.S)
_ATTR = re.compile(r'\b(width|aria-label)="([^"]*)"')


def pdf_enabled() -> bool:
    """Whether PDFs are rendered: ``settings.reports_pdf`` (env ``LVMCAL_REPORTS_PDF``,
    "0" / "false" disables). Defaults to on."""
    try:
        from service.settings import get_settings

        return bool(get_settings().reports_pdf)
    except (AttributeError, ImportError):  # settings without the field
        return os.environ.get("LVMCAL_REPORTS_PDF", "1").strip().lower() not in (
            "0", "false", "no", "off")


def _svg_to_img(match: re.Match) -> str:
    svg = match.group(0)
    head = svg[:svg.index(">")]
    attrs = dict(_ATTR.findall(head))
    width = attrs.get("width", "100%")
    data = base64.b64encode(svg.encode()).decode("ascii")
    return (f'<img class="plot" alt="{attrs.get("aria-label", "")}" '
            f'style="width: {escape(width)}; max-width: 100%; height: auto" '
            f'src="data:image/svg+xml;base64,{data}">')


def print_html(html: str) -> str:
    """The HTML WeasyPrint renders: inline report figures as ``<img>`` of the same SVG."""
    return _INLINE_SVG.sub(_svg_to_img, html)


def _quiet() -> None:
    # WeasyPrint warns once per font that it falls back to fontTools for subsetting
    # (no libharfbuzz-subset on the machine) and fontTools logs table details
    logging.getLogger("weasyprint").setLevel(logging.ERROR)
    logging.getLogger("fontTools").setLevel(logging.ERROR)


def html_to_pdf(html: str) -> bytes:
    """Render a self-contained HTML document (inline CSS and SVG) to PDF bytes."""
    import weasyprint

    _quiet()
    return weasyprint.HTML(string=print_html(html), base_url=None).write_pdf()


_WARM_SVG = ('<svg id="plot-warm" width="40pt" height="20pt" viewBox="0 0 40 20" '
             'xmlns="http://www.w3.org/2000/svg"><text x="2" y="12" '
             'style="font-size: 7.5px; font-family: \'DejaVu Sans\'">1 µm</text></svg>')


def warm_up(pdf: bool | None = None) -> None:
    """Pay a process's one-off rendering costs now (call it at worker start): imports of
    matplotlib and WeasyPrint, matplotlib's font lookup, fontconfig / Pango, WeasyPrint's
    user-agent stylesheet and fontTools' subsetter (on a tiny page in every font the
    report's CSS uses). ``pdf`` defaults to :func:`pdf_enabled`. Never raises.

    Then ``gc.freeze()``: the ~200,000 objects of the loaded libraries move to the
    permanent generation, so the cyclic collector no longer walks them each time a
    report's many short-lived objects (matplotlib artists, WeasyPrint boxes) trigger a
    full collection; without it a warm report took 20-60 % longer, growing from call to
    call until a collection ran (bench/README.md, "Reports")."""
    try:
        from service.reports import plots

        plots.warm_up()
        if pdf if pdf is not None else pdf_enabled():
            css = (Path(__file__).parent / "templates" / "report.css").read_text()
            html_to_pdf(f"<html><head><style>{css}</style></head><body><h1>lvmcal</h1>"
                        "<p>warm <code>up</code> <i>µ</i></p>"
                        f'<figure class="plot">{_WARM_SVG}</figure></body></html>')
    except Exception:  # a warm-up must not stop a worker
        log.exception("report renderer warm-up failed")
    gc.collect()
    gc.freeze()
