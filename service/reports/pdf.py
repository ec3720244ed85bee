"""HTML -> PDF with WeasyPrint (the same HTML the browser shows; print CSS in report.css)."""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)


def pdf_enabled() -> bool:
    """Whether PDFs are rendered: ``settings.reports_pdf`` (env ``LVMCAL_REPORTS_PDF``,
    "0" / "false" disables). Defaults to on."""
    try:
        from service.settings import get_settings

        return bool(get_settings().reports_pdf)
    except (AttributeError, ImportError):  # settings without the field
        return os.environ.get("LVMCAL_REPORTS_PDF", "1").strip().lower() not in (
            "0", "false", "no", "off")


def html_to_pdf(html: str) -> bytes:
    """Render a self-contained HTML document (inline CSS and SVG) to PDF bytes."""
    import weasyprint

    logging.getLogger("weasyprint").setLevel(logging.ERROR)
    logging.getLogger("fontTools").setLevel(logging.ERROR)
    return weasyprint.HTML(string=html, base_url=None).write_pdf()
