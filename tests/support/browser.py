"""Headless Chromium for the console's browser tests: Debian's ``chromium`` driven through its ``chromedriver``
by selenium (from PyPI). Nothing is downloaded: the browser and the driver must be installed (``scripts/venv.sh``
installs them with apt-get where it can). Without them the tests skip on a developer's machine and FAIL in CI
(``CI`` set), where a skipped browser test would prove nothing.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

BROWSERS = ("chromium", "chromium-browser", "google-chrome")
DRIVERS = ("chromedriver",)
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"


def _find(names: tuple[str, ...], extra: tuple[str, ...] = ()) -> str | None:
    for n in names:
        p = shutil.which(n)
        if p:
            return p
    for p in extra:
        if os.access(p, os.X_OK):
            return p
    return None


def browser_paths() -> tuple[str, str]:
    """(browser, driver) or fail/skip (CI: fail) with what to install."""
    browser = _find(BROWSERS)
    driver = _find(DRIVERS, ("/usr/lib/chromium/chromedriver",))
    missing = [what for what, p in (("chromium", browser), ("chromium-driver", driver)) if p is None]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (pip, the dev extra)")
    if missing:
        msg = f"the browser tests need {', '.join(missing)}: apt-get install -y chromium chromium-driver"
        if os.environ.get("CI"):
            pytest.fail(f"{msg} (CI is set: a browser test must run here, not skip)", pytrace=False)
        pytest.skip(msg)
    return browser, driver


def start_chromium(width: int = 1500, height: int = 2000):
    """A headless Chromium session (selenium WebDriver); WebGL through SwiftShader (no GPU needed)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    browser, driver = browser_paths()
    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for arg in (
        "--headless=new",
        "--no-sandbox",  # CI runs as root
        "--disable-dev-shm-usage",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--ignore-gpu-blocklist",
        f"--window-size={width},{height}",
        "--no-first-run",
        "--disable-extensions",
        "--disable-background-networking",
        "--disable-component-update",
    ):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(executable_path=driver), options=opts)
