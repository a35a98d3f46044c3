"""Headless Chromium for the page tests (the HTML report, the API's /docs), through Selenium and
the Debian ``chromium`` and ``chromium-driver`` packages (``scripts/sysdeps.sh`` installs them).

:func:`chromium` skips the test, saying what is missing, only when the browser, its driver or
selenium is absent. The browser resolves no host name but ``localhost`` (every other name maps to
nothing), so a page that needs the internet shows it: its fetches fail and it stays blank.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

CHROMIUM = ("chromium", "chromium-browser")
DRIVER = "chromedriver"


def _find(names: tuple[str, ...]) -> str | None:
    return next((p for p in map(shutil.which, names) if p), None)


@contextlib.contextmanager
def chromium(width: int = 1280, height: int = 900) -> Iterator:
    """A headless Chromium WebDriver with the page's console kept (``console_errors``)."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        pytest.skip("selenium is not installed (pip install -e '.[dev]')")
    binary, driver_path = _find(CHROMIUM), _find((DRIVER,))
    if binary is None or driver_path is None:
        missing = "chromium" if binary is None else "chromium-driver"
        pytest.skip(f"{missing} is not installed (make test installs it with apt: scripts/sysdeps.sh)")
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for arg in (
        "--headless=new",
        "--no-sandbox",  # root in a container: the sandbox needs user namespaces
        "--disable-dev-shm-usage",
        "--disable-gpu",
        "--use-angle=swiftshader",  # WebGL (plotly's 3-D view) in software
        "--enable-unsafe-swiftshader",
        "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE localhost, EXCLUDE 127.0.0.1",
        f"--window-size={width},{height}",
    ):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=Service(driver_path))
    try:
        yield driver
    finally:
        driver.quit()


def console_errors(driver) -> list[str]:
    """The page's console messages of level SEVERE since the last call (errors, failed loads)."""
    return [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def wait_for(predicate: Callable[[], object], timeout: float = 30.0, what: str = "the page") -> object:
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not appear within {timeout} s")
        time.sleep(0.2)


def element_image(element) -> np.ndarray:
    """The element as the browser drew it: (H, W, 3) uint8."""
    return np.asarray(Image.open(io.BytesIO(element.screenshot_as_png)).convert("RGB"))


def distinct_colours(rgb: np.ndarray) -> int:
    """How many distinct colours an image has (a blank or one-colour area has 1 or 2)."""
    return len(np.unique(rgb.reshape(-1, 3), axis=0))


def save_screenshot(driver, path: Path) -> Path:
    driver.save_screenshot(str(path))
    return path
