"""`curvvae demo`, the README's main job, end to end: it must run, execute every strategy the model stores and
meet the free-running fork-tip figures (issue #5): RMS <= 5 mm, max <= 10 mm, orientation RMS <= 3 deg,
final position <= 2 mm. The shipped CurvVAE (synthetic demonstrations) stores 30/45/60 deg, banana-authors
(the paper authors' model of the real demonstrations) 30/45. Each run starts its own private stack, so it
needs nothing else running.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from services.system.demo import GOALS


@pytest.mark.parametrize("model, tilts", [("curvvae", (30, 45, 60)), ("banana-authors", (30, 45))])
def test_curvvae_demo_executes_the_models_stored_strategies_within_the_figures(tmp_path, model, tilts):
    out = tmp_path / "demo"
    args = [] if model == "curvvae" else ["--model", model]  # the README's main job runs the default
    proc = subprocess.run([sys.executable, "-m", "services.system.cli", "demo", "--out", str(out), "--json", *args],
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    runs = summary["runs"]
    assert [r["tilt_deg"] for r in runs] == [float(t) for t in tilts]
    for r in runs:
        assert r["ok"], r
        assert r["rms_mm"] <= GOALS["rms_mm"] and r["max_mm"] <= GOALS["max_mm"], r
        assert r["rms_deg"] <= GOALS["rms_deg"] and r["final_mm"] <= GOALS["final_mm"], r
    names = {p.split("/")[-1] for p in summary["images"]}
    for tilt in tilts:
        assert {f"tilt{tilt}_fork_tip.png", f"tilt{tilt}_joint_tracking.png", f"snapshot_tilt{tilt}.png"} <= names
    for p in summary["images"]:
        assert open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert (out / "demo.json").exists()
