"""The console in a real headless browser (Debian's chromium, driven by selenium) against a running stack.

Scenario: the package's private stack (conftest.py). One chromium loads the operator console's page and a
person's steps are played with real input: the slider moved with the keyboard, numbers typed, buttons
clicked. The page must show the preview and the planner's verdict change, draw the feasibility map, and
after Execute the controller's TRACKING then HOLD (live, at least 10 updates a second); Hold pressed mid-motion
must stop it. Screenshots of each step are kept in runs/test-console/ (printed), and skip saying so where
chromium is absent (CI installs it: .ci/run).
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from . import browser as chromium
from .conftest import wait_for

SHOTS = Path(__file__).resolve().parents[3] / "runs" / "test-console"

pytestmark = pytest.mark.skipif(chromium.missing() is not None, reason=f"no browser: {chromium.missing()}")


@pytest.fixture(scope="module")
def page(console_stack):
    SHOTS.mkdir(parents=True, exist_ok=True)
    print(f"console screenshots in {SHOTS}")
    b = chromium.Browser()
    try:
        b.driver.get(console_stack.operator.base + "/")
        wait_for(lambda: b.stats()["previews"] >= 1, 60, "the first preview")
        yield b
    finally:
        b.close()


def _shot(b, name: str) -> None:
    b.driver.save_screenshot(str(SHOTS / f"{name}.png"))


def _text(b, element_id: str) -> str:
    return b.driver.find_element("id", element_id).text


def _wait_preview(b, after: int, timeout_s: float = 30) -> None:
    wait_for(lambda: b.stats()["previews"] > after and not b.driver.execute_script("return S.inflight || !!S.pending"),
             timeout_s, "the preview of the latest input")


def test_moving_a_slider_changes_the_preview_and_the_verdict(page, console_stack):
    from selenium.webdriver.common.keys import Keys

    b = page
    assert _text(b, "verdict").startswith("planned:")
    before = {k: _text(b, k) for k in ("verdict", "tilt", "azimuth")}
    n = b.stats()["previews"]
    slider = b.driver.find_element("id", "z2")
    slider.send_keys(Keys.END)  # the keyboard's way to drag it to the end of the latent box
    _wait_preview(b, n)
    after = {k: _text(b, k) for k in ("verdict", "tilt", "azimuth")}
    assert after["tilt"] != before["tilt"] and after["verdict"] != before["verdict"], (before, after)
    shown = b.driver.execute_script("return S.shown.latent")
    box_hi = b.driver.execute_script("return S.model.hi")
    assert shown[2] == float(slider.get_attribute("value"))  # the preview on screen is of the slider's new value
    assert abs(shown[2] - box_hi[2]) <= 0.01  # at the end of the latent box (to the slider's step)
    _shot(b, "1-slider")
    # far outside the latent box, typed: the planner refuses it and the page says why
    n = b.stats()["previews"]
    number = b.driver.find_element("id", "n0")
    number.clear()
    number.send_keys("40", Keys.ENTER)
    _wait_preview(b, n)
    verdict = _text(b, "verdict")
    assert verdict.startswith("refused (latent_out_of_distribution)") and "Mahalanobis" in verdict, verdict
    assert "OUT OF DISTRIBUTION" in _text(b, "ood")
    _shot(b, "2-refused")


def test_the_feasibility_map_is_drawn_and_cached(page, console_stack):
    b = page
    b.driver.find_element("id", "tilt-30").click()
    wait_for(lambda: _text(b, "verdict").startswith("planned:"), 60, "the 30-degree latent's preview")
    maps = b.stats()["maps"]
    b.driver.find_element("id", "run-map").click()
    wait_for(lambda: b.stats()["maps"] > maps or b.stats()["lastError"].startswith("feasibility"), 150,
             "the feasibility map")
    planner_log = console_stack.stack.log_path("planner")
    assert b.stats()["maps"] > maps, (f"{b.stats()['lastError']}; last lines of {planner_log}:\n"
                                      + "".join(planner_log.read_text(errors="replace").splitlines(True)[-20:]))
    status = _text(b, "map-status")
    assert "11×11 planned in" in status and "planned " in status, status
    print(f"watch: {status}")
    kinds = b.driver.execute_script("return document.getElementById('plotmap').data.map(t => t.type)")
    assert kinds == ["heatmap", "contour", "scatter"]
    _shot(b, "3-map")
    b.driver.find_element("id", "run-map").click()
    wait_for(lambda: b.stats()["maps"] > maps + 1, 60, "the map again")
    assert "from the planner's cache" in _text(b, "map-status")


def test_execute_shows_tracking_then_hold(page, console_stack):
    b = page
    b.driver.find_element("id", "tilt-30").click()
    wait_for(lambda: _text(b, "verdict").startswith("planned:") and b.driver.find_element("id", "execute").is_enabled(),
             60, "a planned preview of the 30-degree latent")
    b.driver.execute_script("window.consoleStats.modes = [window.consoleStats.mode]")
    b.driver.find_element("id", "execute").click()
    wait_for(lambda: "TRACKING" in b.stats()["modes"], 30, "TRACKING")
    rate = wait_for(lambda: b.stats().get("updatesPerSecond", 0) >= 10 and b.stats()["updatesPerSecond"], 5,
                    "at least 10 updates a second")
    time.sleep(2.0)
    _shot(b, "4-tracking")
    wait_for(lambda: b.stats()["mode"] == "HOLD", 60, "HOLD at the end of the motion")
    modes = b.stats()["modes"]
    assert modes.index("TRACKING") < len(modes) - 1 and modes[-1] == "HOLD", modes
    assert "holding at the end" in _text(b, "reason"), _text(b, "reason")
    wait_for(lambda: " done " in _text(b, "exec"), 10, "the execution's outcome")
    assert b.stats()["errors"] == 0 or not b.stats()["lastError"].startswith("execut"), b.stats()["lastError"]
    print(f"watch: {rate} updates/s while tracking")


def test_hold_stops_a_motion_midway(page, console_stack):
    b = page
    b.driver.find_element("id", "tilt-45").click()
    wait_for(lambda: _text(b, "verdict").startswith("planned:") and b.driver.find_element("id", "execute").is_enabled(),
             60, "a planned preview of the 45-degree latent")
    b.driver.execute_script("window.consoleStats.modes = [window.consoleStats.mode]")
    b.driver.find_element("id", "execute").click()
    wait_for(lambda: "TRACKING" in b.stats()["modes"], 30, "TRACKING")
    time.sleep(1.5)
    b.driver.find_element("id", "hold").click()
    wait_for(lambda: b.stats()["mode"] == "HOLD", 10, "HOLD after Hold")
    assert "hold from the console" in _text(b, "reason"), _text(b, "reason")
    progress = b.driver.execute_script("return parseFloat(document.getElementById('progress').style.width)")
    assert progress < 100.0, progress
    _shot(b, "5-held")
    events = _text(b, "events")
    assert "hold_requested" in events and "hold_received" in events, events[:2000]
