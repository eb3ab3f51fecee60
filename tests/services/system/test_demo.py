"""`curvvae demo`, the README's main job, end to end: it must run, execute every strategy the model stores and
meet the free-running fork-tip figures: RMS <= 5 mm, max <= 10 mm, orientation RMS <= 3 deg,
final position <= 2 mm. The shipped CurvVAE (synthetic demonstrations) stores 30/45/60 deg, banana-authors
(the paper authors' model of the real demonstrations) 30/45. Each run starts its own private stack, so it
needs nothing else running.

The stack runs free in real time on this 2-core virtual machine, whose host now and then takes the CPUs
for many milliseconds: the controller's loop then wakes late while the arm runs on under the last effort,
and the controller faults on a speed it measures (state_velocity) or on a state that came late
(stale_state). A run that fails only that way is run again, up to ATTEMPTS runs in all, with a warning
that names the faults; every other failure (a refused plan, a figure missed, a crash), or those faults in
every run, fails the test.
"""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from mcap.reader import make_reader

from services.system.demo import GOALS


@pytest.mark.parametrize("model, tilts", [("curvvae", (30, 45, 60)), ("banana-authors", (30, 45))])
def test_curvvae_demo_executes_the_models_stored_strategies_within_the_figures(tmp_path, model, tilts):
    args = [] if model == "curvvae" else ["--model", model]  # the README's main job runs the default
    for attempt in range(1, ATTEMPTS + 1):
        out = tmp_path / f"demo-{attempt}"
        proc, summary = _demo(out, args)
        stalls = _host_stall_faults(proc, summary)
        if not stalls or attempt == ATTEMPTS:
            break
        warnings.warn(f"demo of {model}, attempt {attempt}: the host stalled the loops ({'; '.join(stalls)})")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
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
    # the stack's recorder: one MCAP file per execution, each named by its run, opened with the mcap reader
    files = sorted((out / "recordings").glob("*_demo-tilt*.mcap"))
    assert [Path(r["recording"]) for r in runs] == files, (files, [r["recording"] for r in runs])
    for r, path in zip(runs, files):
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        assert counts["/fork/latent"] == 1 and counts["/controller/trajectory"] == 1 and counts["/robot/state"] > 1000
        assert meta["execution"]["outcome"] == "done" and meta["execution"]["command_id"].endswith(
            f"tilt{int(r['tilt_deg'])}")


ATTEMPTS = 3
# the controller's words for those faults (the demo quotes them after "controller fault: ") and for the hold
# that ends them (a motion reports the event that stopped it: the fault, or its recovery when that came first)
TIMING_FAULTS = ("measured state out of bounds", "no robot state for", "measured state back within bounds",
                 "robot state is back")


def _demo(out, args):
    proc = subprocess.run([sys.executable, "-m", "services.system.cli", "demo", "--out", str(out), "--json", *args],
                          capture_output=True, text=True, timeout=400)
    try:
        summary = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        summary = None
    return proc, summary


def _host_stall_faults(proc, summary) -> list[str]:
    """The failed motions' messages when every failure was a controller fault a stalled host causes, else []."""
    if proc.returncode == 0 or summary is None:
        return []
    failed = [r for r in summary["runs"] if not r["ok"]]
    if failed and all(any(words in r["message"] for words in TIMING_FAULTS) for r in failed) \
            and all(r["meets_goals"] for r in summary["runs"] if r["ok"]):
        return [f"{r['tilt_deg']:g} deg: {r['message']}" for r in failed]
    return []
