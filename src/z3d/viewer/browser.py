"""Headless Chromium for the viewer's browser test, its screenshot and the latency benchmark.

Software WebGL (SwiftShader) renders viser's canvas on machines with no GPU or display; the
flags are those of the project's browser-testing notes. Nothing is downloaded: selenium is
pointed at the system's ``chromedriver``. selenium is imported only when a browser is opened.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = [
    "CHROMEDRIVER",
    "CHROMIUM",
    "chromium_available",
    "close_notifications",
    "element_pixels",
    "find_panel_image",
    "open_chromium",
    "page_pixels",
    "panel_source",
    "panel_updates",
    "watch_panel",
    "wait_for",
]

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


def chromium_available() -> bool:
    """Both the browser and its driver are installed."""
    return Path(CHROMIUM).is_file() and Path(CHROMEDRIVER).is_file()


def open_chromium(url: str, *, width: int = 1280, height: int = 800):
    """A headless Chromium (selenium WebDriver) showing ``url``, with a fresh profile.

    The profile directory is removed when the driver quits (``driver.quit()``).
    """
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="z3d-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in (*_FLAGS, f"--window-size={width},{height}", f"--user-data-dir={profile}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    quit_driver = driver.quit

    def quit_and_clean() -> None:
        try:
            quit_driver()
        finally:
            shutil.rmtree(profile, ignore_errors=True)

    driver.quit = quit_and_clean  # type: ignore[method-assign]
    driver.get(url)
    return driver


def wait_for(predicate, *, timeout: float, interval: float = 0.25, what: str = "condition"):
    """Poll ``predicate()`` until it returns a value (not None / False / an empty list); raises
    TimeoutError naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value is not None and value is not False and not (isinstance(value, (list, tuple)) and not value):
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not reached within {timeout:.0f} s")
        time.sleep(interval)


def find_panel_image(driver, label: str):
    """The ``<img>`` of the GUI image whose label is ``label`` (None when not on the page)."""
    from selenium.webdriver.common.by import By

    for elem in driver.find_elements(By.XPATH, f"//*[normalize-space(text())='{label}']"):
        imgs = elem.find_elements(By.XPATH, "following::img[1]")
        if imgs and imgs[0].size["width"] > 16:
            return imgs[0]
    return None


def panel_source(driver, label: str) -> str | None:
    """The ``src`` of the GUI image labelled ``label`` (cheap to poll: one script call)."""
    return driver.execute_script(
        """
        const label = [...document.querySelectorAll('*')].find(
            (e) => e.childElementCount === 0 && e.textContent.trim() === arguments[0]);
        if (!label) return null;
        const img = document.evaluate('following::img[1]', label, null,
            XPathResult.FIRST_ORDERED_NODE_TYPE, null).singleNodeValue;
        return img ? img.src : null;
        """,
        label,
    )


def watch_panel(driver, label: str) -> None:
    """Record in the page the wall-clock time (ms) of every new ``src`` of the panel ``label``.

    Read them back with :func:`panel_updates`; a MutationObserver catches the change when the
    browser applies it, independent of how often the caller polls.
    """
    driver.execute_script(
        """
        const label = arguments[0];
        window.__z3dPanelUpdates = [];
        let last = null;
        const current = () => {
            const node = [...document.querySelectorAll('*')].find(
                (e) => e.childElementCount === 0 && e.textContent.trim() === label);
            if (!node) return null;
            const img = document.evaluate('following::img[1]', node, null,
                XPathResult.FIRST_ORDERED_NODE_TYPE, null).singleNodeValue;
            return img ? img.src : null;
        };
        last = current();
        new MutationObserver(() => {
            const src = current();
            if (src !== last) { last = src; window.__z3dPanelUpdates.push(Date.now()); }
        }).observe(document.body, {subtree: true, childList: true, attributes: true, attributeFilter: ['src']});
        """,
        label,
    )


def panel_updates(driver) -> list[float]:
    """Wall-clock times (seconds) at which the watched panel changed (:func:`watch_panel`)."""
    return [t / 1000.0 for t in driver.execute_script("return window.__z3dPanelUpdates || [];")]


def _png_pixels(png: bytes) -> np.ndarray:
    import io

    from PIL import Image

    with Image.open(io.BytesIO(png)) as image:
        return np.asarray(image.convert("RGB"))


def page_pixels(driver) -> np.ndarray:
    """A screenshot of the window. Shapes: -> [H, W, 3] uint8."""
    return _png_pixels(driver.get_screenshot_as_png())


def element_pixels(element) -> np.ndarray:
    """A screenshot of one element. Shapes: -> [h, w, 3] uint8."""
    return _png_pixels(element.screenshot_as_png)


def close_notifications(driver) -> None:
    """Close viser's toasts (e.g. "Software WebGL rendering detected") so they hide nothing."""
    from selenium.webdriver.common.by import By

    for button in driver.find_elements(By.CSS_SELECTOR, ".mantine-Notification-closeButton"):
        with contextlib.suppress(Exception):  # a toast that closed itself meanwhile
            button.click()
