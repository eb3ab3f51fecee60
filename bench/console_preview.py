"""The latent console's live preview, measured in a real browser: slider input -> preview plotted, p50 <= 100 ms.

    python bench/console_preview.py [--moves 60] [--screenshot docs/console.png]

Starts a private stack with the console (services.system.stack.Stack, console=True), opens its page in
headless chromium (Debian's chromium + chromedriver, driven by selenium: tests/services/console/browser.py),
and moves the z1 slider `--moves` times with the keyboard (PageUp / PageDown: real input events), waiting
`--gap-ms` between moves. The page times each preview itself (performance.now() from the slider's input event
to both plots updated by Plotly.react, the planner's dry-run verdict included) and keeps only the newest
waiting input (latest wins). Prints p50 / p99 of those times against the goal, the watch's updates per
second, and, last, one line of JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.system.stack import Stack, free_offset  # noqa: E402
from tests.services.console import browser as chromium  # noqa: E402

GOAL_MS = 100.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise SystemExit(f"error: timed out after {timeout_s:g} s waiting for {what}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--moves", type=int, default=60, help="slider moves (default 60)")
    p.add_argument("--gap-ms", type=float, default=250.0, help="pause between moves (default 250 ms)")
    p.add_argument("--screenshot", type=Path, default=None, help="save a screenshot of the page at the end")
    p.add_argument("--logs", type=Path, default=None, help="service logs (default: a temporary folder)")
    args = p.parse_args(argv)
    why = chromium.missing()
    if why:
        print(f"error: {why}", file=sys.stderr)
        return 2
    from selenium.webdriver.common.keys import Keys

    logs = args.logs or Path(tempfile.mkdtemp(prefix="console-bench-"))
    port = _free_port()
    stack = Stack(port_offset=free_offset(), metrics_base_port=0, log_dir=logs, console=True, console_port=port)
    stack.start()
    browser = None
    try:
        with stack.session("bench") as session:
            stack.wait_ready(session, 180)
        browser = chromium.Browser()
        d = browser.driver
        d.get(f"http://127.0.0.1:{port}/")
        _wait(lambda: browser.stats()["previews"] >= 1, 120, "the first preview")
        # warm-up: the first Plotly renders (WebGL context, fonts) are not what a person moving a slider sees
        slider = d.find_element("id", "z1")
        for key in (Keys.PAGE_UP, Keys.PAGE_DOWN) * 3:
            slider.send_keys(key)
            time.sleep(args.gap_ms / 1e3)
        _wait(lambda: not d.execute_script("return S.inflight || !!S.pending"), 30, "the warm-up previews")
        d.execute_script("for (const k of ['previewMs', 'serverMs', 'waitMs', 'fetchMs', 'drawMs'])"
                         " window.consoleStats[k] = []")
        for i in range(args.moves):
            slider.send_keys(Keys.PAGE_UP if (i // 4) % 2 == 0 else Keys.PAGE_DOWN)
            time.sleep(args.gap_ms / 1e3)
        _wait(lambda: not d.execute_script("return S.inflight || !!S.pending"), 30, "the last preview")
        stats = browser.stats()
        ms = np.asarray(stats["previewMs"], dtype=np.float64)
        server = np.asarray(stats["serverMs"], dtype=np.float64)
        parts = {k: np.asarray(stats[k], dtype=np.float64) for k in ("waitMs", "fetchMs", "drawMs")}
        rates = []
        for _ in range(5):
            time.sleep(0.5)
            rates.append(browser.stats().get("updatesPerSecond", 0))
        if args.screenshot:
            args.screenshot.parent.mkdir(parents=True, exist_ok=True)
            d.find_element("id", "tilt-30").click()
            _wait(lambda: d.find_element("id", "verdict").text.startswith("planned"), 60, "the 30-degree preview")
            time.sleep(1.0)
            d.save_screenshot(str(args.screenshot))
    finally:
        if browser is not None:
            browser.close()
        stack.stop()
    if len(ms) == 0:
        print("error: no preview was timed", file=sys.stderr)
        return 1
    p50, p99 = np.percentile(ms, (50, 99))
    met = bool(p50 <= GOAL_MS)
    print(f"console preview, slider input -> plots updated in the browser ({len(ms)} previews of {args.moves} moves, "
          f"{os.cpu_count()} CPUs): p50 {p50:.1f} ms, p99 {p99:.1f} ms, max {ms.max():.1f} ms; goal p50 <= "
          f"{GOAL_MS:.0f} ms: {'met' if met else 'NOT met'}")
    s50, s99 = np.percentile(server, (50, 99))
    print(f"  of which the console's answer (model server + the planner's dry run, in parallel): p50 {s50:.1f} ms, "
          f"p99 {s99:.1f} ms; the rest is the request and the two plots in the browser")
    split = {k: np.percentile(v, (50, 99)) for k, v in parts.items()}
    print("  split: " + "; ".join(f"{name} p50 {split[k][0]:.1f} ms, p99 {split[k][1]:.1f} ms" for k, name in (
        ("waitMs", "queued behind the preview in flight"), ("fetchMs", "request -> reply parsed"),
        ("drawMs", "reply -> page and plots updated"))))
    print(f"watch: {min(rates)}-{max(rates)} controller-state updates/s in the page (goal >= 10)")
    print(json.dumps({"benchmark": "console_preview", "previews": int(len(ms)), "moves": args.moves,
                      "p50_ms": round(float(p50), 2), "p99_ms": round(float(p99), 2), "max_ms": round(float(ms.max()), 2),
                      "server_p50_ms": round(float(s50), 2), "server_p99_ms": round(float(s99), 2),
                      **{f"{k[:-2]}_{q}_ms": round(float(split[k][i]), 2) for k in split
                         for i, q in enumerate(("p50", "p99"))},
                      "goal_p50_ms": GOAL_MS, "met": met, "updates_per_s_min": min(rates),
                      "updates_per_s_max": max(rates)}))
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
