"""`curvvae trials run` on a stack with the sim judging: a reduced Fig. 7 plan end to end, the runner killed with
SIGKILL in the middle of a trial and resumed.

Scenario: a private stack (model server with the shipped models, sim robot with its banana slice, rt
controller, planner) is started for the module. The plan is the paper's seven strategies, one trial each,
on the ceramic plate. The runner is a real subprocess reaching the stack by its port offset. While the
third trial executes (its attempt line written, no record yet, its command on the wire) the runner gets
SIGKILL. Then: two records, three attempts, the third trial interrupted. The runner started again with
the folder alone resumes: the interrupted trial runs again as attempt 2, the others as before, and the run
completes with every trial recorded exactly once, none lost, none counted twice; the report counts seven
trials and one interrupted attempt.

Every record says what was placed (the sim's FoodState: on the plate, not skewered, within the plan's
jitter of the mark), what ran (the latent put on fork/latent naming its model, or the baseline on
fork/baseline; the planner's report naming the strategy), what the sim said after the 5 s hold, and a
verdict consistent with it. The stack runs free in real time on a shared 2-core machine: a controller
fault from a host stall is recorded as such and the trial tried again once (the runner's --retries 1);
only a trial that faulted both times may end not judged, and only for that reason.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

import curvvae
from services.model_server.config import DEFAULT_MODELS_DIR
from services.system.stack import Stack, free_offset
from services.trials import report
from services.trials.plan import STRATEGIES, load
from services.trials.records import RunFolder, final_records, interrupted
from tests.services.runtime.helpers import REPO

MODELS = Path(curvvae.__file__).parent / "default_models"
PLATE = "ceramic"


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    st = Stack(port_offset=free_offset(), metrics_base_port=0, log_dir=tmp_path_factory.mktemp("logs"),
               args={"model_server": ["--models-dir", str(DEFAULT_MODELS_DIR)]})
    st.start()
    try:
        with st.session("test_trials") as session:
            st.wait_ready(session, 90)
        yield st
    finally:
        codes = st.stop()
        assert all(c == 0 for c in codes.values()), codes


def _runner(stack, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.system.cli", "trials", "run", *args, "--port-offset",
                             str(stack.port_offset), "--retries", "1"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _lines(path: Path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


def test_a_reduced_plan_runs_judged_by_the_sim_and_survives_a_kill_9_mid_trial(stack, tmp_path):
    plan_file, out = tmp_path / "plan.json", tmp_path / "run"
    made = subprocess.run([sys.executable, "-m", "services.system.cli", "trials", "plan", "-o", str(plan_file),
                           "--trials-per-strategy", "1", "--plates", PLATE, "--seed", "7"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    plan = load(plan_file)
    run = RunFolder(out)

    # the first runner: killed while its third trial executes
    t0 = time.monotonic()
    first = _runner(stack, "--plan", str(plan_file), "--out", str(out))
    try:
        deadline = time.monotonic() + 240
        while not (_lines(run.attempts.path) == 3 and _lines(run.records.path) == 2):
            assert first.poll() is None, first.stdout.read()[-3000:]
            assert time.monotonic() < deadline, "the runner did not reach its third trial"
            time.sleep(0.05)
        time.sleep(2.5)  # into the motion (placed, put, planned, moving): mid-trial
        assert _lines(run.records.path) == 2
        first.send_signal(signal.SIGKILL)
        first.wait(10)
    finally:
        if first.poll() is None:
            first.kill()
    killed_s = time.monotonic() - t0
    assert first.returncode == -signal.SIGKILL
    attempts, records = run.attempts.read(), run.read_records(plan.sha256)
    assert len(attempts) == 3 and len(records) == 2
    third = attempts[2]["trial_id"]
    assert interrupted(attempts, records) == [(third, 1)]
    assert third == plan.trials[2].id or any(r["outcome"] == "not_judged" for r in records)  # a retry shifts it

    # the second runner, with the folder alone: resumes and completes
    second = _runner(stack, "--out", str(out), "--json")
    text, _ = second.communicate(timeout=420)
    assert second.returncode == 0, text[-4000:]
    summary = json.loads(text.strip().splitlines()[-1])

    attempts, records = run.attempts.read(), run.read_records(plan.sha256)
    final = final_records(records)
    ids = [t.id for t in plan.trials]
    assert sorted(final) == sorted(ids)  # none lost
    assert len({(r["trial_id"], r["attempt"]) for r in records}) == len(records)  # no attempt recorded twice
    judged = [r for r in records if r["outcome"] != "not_judged"]
    assert len({r["trial_id"] for r in judged}) == len(judged)  # no trial judged twice
    assert interrupted(attempts, records) == [(third, 1)]
    assert final[third]["attempt"] >= 2  # run again after the kill
    assert summary["trials_planned"] == summary["trials_completed"] == 7
    assert summary["strategies"] == list(STRATEGIES) and summary["plates"] == [PLATE]
    s = report.summarise(plan, records, attempts)
    assert s["attempts_interrupted"] == 1
    assert summary["controller_faults"] == s["controller_faults"] == sum(r["reason"] == "controller_fault"
                                                                        for r in records)

    for r in records:
        _check_record(plan, r)
    stalled = [f"{r['trial_id']}: {r['detail']}" for r in final.values() if r["outcome"] == "not_judged"]
    if summary["controller_faults"]:
        warnings.warn(f"{summary['controller_faults']} controller faults (a stalled host); not judged: {stalled}")
    assert all(r["reason"] == "controller_fault" for r in final.values() if r["outcome"] == "not_judged"), stalled
    assert summary["trials_judged"] >= 7 - len(stalled) and summary["trials_judged"] >= 5
    per_trial = (time.monotonic() - t0) / len(records)
    print(f"{len(records)} attempts; {per_trial:.1f} s per attempt overall, {s['wall_s_per_trial']:.1f} s by the "
          f"records; killed after {killed_s:.0f} s")
    assert (out / "report.md").exists() and (out / "fig7.png").exists()


def _check_record(plan, r: dict) -> None:
    s = plan.strategy(r["strategy"])
    assert r["plate"] == PLATE and r["judge"] == "sim" and r["command_id"] == f"{r['trial_id']}.{r['attempt']}"
    placed = r["placed"]
    assert placed is not None and placed["plate"] == PLATE and placed["on_plate"] and not placed["skewered"]
    offset = [p - m for p, m in zip(placed["placed_m"][:2], placed["marked_m"][:2])]
    assert sum(v * v for v in offset) ** 0.5 <= plan.jitter_m + 1e-9
    put = json.loads(r["put"])
    if s.learned:
        assert put["latent"] == list(s.latent) and put["model"] == s.model
        assert r["weights_sha256"] == s.weights_sha256
    else:
        assert put["baseline"] == s.name and r["baseline"] == s.baseline
    if r["reason"] == "controller_fault":
        return
    assert r["execution"]["ok"], r["execution"]
    assert r["trajectory_id"] == r["command_id"]
    report_strategy = r["planner_report"].get("strategy")
    assert report_strategy == ("learned" if s.learned else s.name), r["planner_report"]
    # the stack's recorder: the record names the execution's MCAP file
    assert r["recording"].endswith(f"_{r['command_id']}.mcap") and Path(r["recording"]).is_file(), r["recording"]
    after = r["after"]
    assert after["placement"] == placed["placement"]
    assert r["timings"]["hold_s"] >= 5.0
    if r["outcome"] == "success":
        assert after["skewered"] and after["depth_m"] > 0
    else:
        assert not after["skewered"] and r["reason"] in ("missed", "slid", "fell")
        assert (r["reason"] == "missed") == (after["punctured_at_s"] is None)
