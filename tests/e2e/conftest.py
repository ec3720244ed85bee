"""Browser fixtures: a live ``lvmcal serve`` and headless Chromium driven by selenium.

The browser is Debian's ``chromium`` with ``chromium-driver``, installed by
``scripts/install-browser.sh`` (``scripts/test`` runs it). Where it could not be installed
the tests skip and say why. Screenshots go to ``$LVMCAL_CONSOLE_SCREENSHOTS`` (the README's
are made with ``LVMCAL_CONSOLE_SCREENSHOTS=docs/console``), else to the test's tmp dir.
"""

from __future__ import annotations

import base64
import io
import os
import shutil
from pathlib import Path

import pytest

from tests.conftest import ROOT

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


def _why_no_browser() -> str | None:
    if Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists():
        return None
    log = ROOT / ".venv" / ".browser-install.log"
    why = log.read_text(errors="replace").strip().splitlines()[-1] if log.exists() else \
        "scripts/install-browser.sh was not run"
    return (f"no headless browser ({CHROMIUM} and {CHROMEDRIVER} are needed: Debian's "
            f"chromium and chromium-driver): {why}")


@pytest.fixture(scope="session")
def browser():
    """One headless Chromium for the session (cookies are cleared per test)."""
    why = _why_no_browser()
    if why:
        pytest.skip(why)
    os.environ.setdefault("SE_OFFLINE", "true")  # selenium manager: never download
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--window-size=1360,1000", "--lang=en-GB", "--force-device-scale-factor=1"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


@pytest.fixture
def shots(tmp_path):
    """``shot(driver, name)``: a full-page PNG of the current page in the screenshot dir."""
    out = Path(os.environ.get("LVMCAL_CONSOLE_SCREENSHOTS") or tmp_path / "console")
    if not out.is_absolute():
        out = ROOT / out
    out.mkdir(parents=True, exist_ok=True)

    def shot(driver, name: str) -> Path:
        m = driver.execute_cdp_cmd("Page.getLayoutMetrics", {})["cssContentSize"]
        clip = {"x": 0, "y": 0, "width": m["width"], "height": min(m["height"], 7000),
                "scale": 1}
        data = driver.execute_cdp_cmd("Page.captureScreenshot", {
            "format": "png", "captureBeyondViewport": True, "clip": clip})["data"]
        path = out / f"{name}.png"
        from PIL import Image  # a 256-colour palette keeps the committed PNGs small

        Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB").quantize(256).save(
            path, optimize=True)
        return path

    shot.dir = out
    return shot
