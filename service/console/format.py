"""Jinja filters of the console: times with their offset, numbers with units, verdicts
and statuses as text (with a symbol; colour is only a third carrier)."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Any

from markupsafe import Markup

#: verdict -> (symbol, text); the CSS class adds colour
VERDICTS = {"pass": ("✓", "PASS"), "fail": ("✗", "FAIL"), "warn": ("!", "WARN")}
STATUS_SYMBOLS = {"active": "●", "approved": "✓", "candidate": "○", "rejected": "✗",
                  "superseded": "↷", "retired": "⊘", "queued": "…", "running": "▶",
                  "succeeded": "✓", "failed": "✗"}


def when(value: datetime | str | None) -> Markup:
    """``<time>`` in UTC, written with its offset: 2026-12-15 12:31:05 +00:00."""
    if value is None or value == "":
        return Markup("—")
    if isinstance(value, str):
        value = datetime.fromisoformat(value)
    if value.tzinfo is None:
        value = value.replace(tzinfo=UTC)
    value = value.astimezone(UTC)
    text = value.strftime("%Y-%m-%d %H:%M:%S +00:00")
    return Markup('<time datetime="{}">{}</time>').format(value.isoformat(), text)


def num(value: Any, digits: int = 4, unit: str = "") -> str:
    """A number with ``digits`` significant digits (plain when small), and its unit."""
    if value is None:
        return "—"
    try:
        x = float(value)
    except (TypeError, ValueError):
        return str(value)
    if not math.isfinite(x):
        text = str(x)
    elif x != 0 and (abs(x) >= 1e6 or abs(x) < 1e-4):
        text = f"{x:.{digits - 1}e}"
    else:
        text = f"{x:.{digits}g}" if abs(x) < 10 ** digits else f"{x:.0f}"
    return f"{text} {unit}".rstrip()


def fixed(value: Any, decimals: int = 4, unit: str = "") -> str:
    """A number with a fixed number of decimals (coordinates in mm) and its unit."""
    if value is None:
        return "—"
    return f"{float(value):.{decimals}f} {unit}".rstrip()


def verdict(value: str | None) -> Markup:
    """A QA verdict as a badge: symbol and word (PASS / FAIL), coloured by class."""
    if not value:
        return Markup('<span class="badge verdict-none">– not recorded</span>')
    symbol, text = VERDICTS.get(value, ("?", str(value).upper()))
    return Markup('<span class="badge verdict-{}"><span aria-hidden="true">{}</span> {}'
                  '</span>').format(value, symbol, text)


def status(value: str | None) -> Markup:
    """A version or job status as a badge (symbol and word)."""
    if not value:
        return Markup("—")
    return Markup('<span class="badge status-{}"><span aria-hidden="true">{}</span> {}'
                  '</span>').format(value, STATUS_SYMBOLS.get(value, "·"), value)


def short(value: str | None, n: int = 12) -> str:
    """A long identifier or hash cut to ``n`` characters (the full value in a title)."""
    return "—" if not value else value if len(value) <= n else value[:n] + "…"


def register(env) -> None:
    env.filters.update(when=when, num=num, fixed=fixed, verdict=verdict, status=status,
                       short=short)
