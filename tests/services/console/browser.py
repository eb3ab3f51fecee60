"""A real headless browser for the console's tests and bench/console_preview.py: Debian's chromium and its
chromedriver (apt-get install chromium chromium-driver), driven by selenium. Nothing is downloaded: selenium
is pointed at the installed driver, and chromium is started with what keeps it off the network."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader",  # WebGL (Plotly's 3-D plot) on the CPU: there is no GPU
         "--window-size=1600,1100")
COMMAND_TIMEOUT_S = 600


def missing() -> str | None:
    """Why no browser test can run here, or None."""
    for path in (CHROMIUM, CHROMEDRIVER):
        if not path.exists():
            return f"{path} is not installed (sudo apt-get install chromium chromium-driver; scripts/setup.sh installs them when run as root)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[test]')"
    return None


class Browser:
    """One chromium with an empty profile, removed on close."""

    def __init__(self) -> None:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
        from selenium.webdriver.chromium.remote_connection import ChromiumRemoteConnection
        from selenium.webdriver.remote.client_config import ClientConfig

        self.profile = tempfile.mkdtemp(prefix="console-chromium-")
        options = webdriver.ChromeOptions()
        options.binary_location = str(CHROMIUM)
        options.page_load_strategy = "eager"  # the page's own script reports when it has drawn
        for flag in (*FLAGS, f"--user-data-dir={self.profile}"):
            options.add_argument(flag)
        self.service = Service(str(CHROMEDRIVER))
        self.service.start()
        # as webdriver.Chrome does, with a longer command timeout than its 120 s: a loaded 2-core machine may
        # take minutes to start chromium
        executor = ChromiumRemoteConnection(self.service.service_url, "goog", "chrome", client_config=ClientConfig(
            remote_server_addr=self.service.service_url, timeout=COMMAND_TIMEOUT_S))
        try:
            self.driver = webdriver.Remote(command_executor=executor, options=options)
            # the page's first 3-D plot (WebGL on the CPU) may hold its main thread for seconds on a loaded host
            self.driver.set_script_timeout(COMMAND_TIMEOUT_S)
        except Exception:
            self.service.stop()
            shutil.rmtree(self.profile, ignore_errors=True)
            raise

    def stats(self) -> dict:
        return self.driver.execute_script("return window.consoleStats")

    def close(self) -> None:
        try:
            self.driver.quit()
        finally:
            self.service.stop()
            shutil.rmtree(self.profile, ignore_errors=True)
