"""`curvvae demo`, the README's main job, end to end: it must run, execute all three strategies and meet
the free-running fork-tip figures (issue #5): RMS <= 5 mm, max <= 10 mm, orientation RMS <= 3 deg,
final position <= 2 mm. It starts its own private stack, so it needs nothing else running.
"""

from __future__ import annotations

import json
import subprocess
import sys

from services.system.demo import GOALS


def test_curvvae_demo_executes_the_three_strategies_within_the_figures(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "curvvae.cli", "demo", "--out", str(out), "--json"],
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    runs = summary["runs"]
    assert [r["tilt_deg"] for r in runs] == [30.0, 45.0, 60.0]
    for r in runs:
        assert r["ok"], r
        assert r["rms_mm"] <= GOALS["rms_mm"] and r["max_mm"] <= GOALS["max_mm"], r
        assert r["rms_deg"] <= GOALS["rms_deg"] and r["final_mm"] <= GOALS["final_mm"], r
    names = {p.split("/")[-1] for p in summary["images"]}
    for tilt in (30, 45, 60):
        assert {f"tilt{tilt}_fork_tip.png", f"tilt{tilt}_joint_tracking.png", f"snapshot_tilt{tilt}.png"} <= names
    for p in summary["images"]:
        assert open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert (out / "demo.json").exists()
