"""The realtime options are optional: each is applied or refused with a warning, never an exception."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from services.runtime.realtime import (GcPause, KeepAwake, apply, keep_awake, lock_memory, pin_cpus, sched_fifo,
                                       set_switch_interval)


def _in_a_thread(fn):
    """Run `fn` in a throw-away thread: the per-thread policy and affinity go with it."""
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("result", fn()))
    t.start()
    t.join(5)
    return out["result"]


def test_sched_fifo_is_applied_to_the_calling_thread_or_refused_with_a_warning():
    def attempt():
        warning = sched_fifo(10)
        return warning, os.sched_getscheduler(0)
    warning, policy = _in_a_thread(attempt)
    if warning is None:
        assert policy == os.SCHED_FIFO
    else:
        assert "SCHED_FIFO priority 10 refused" in warning and policy != os.SCHED_FIFO
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # this thread is untouched
    assert "refused" in sched_fifo(1000)  # an impossible priority is a warning too


def test_cpu_affinity_is_applied_or_refused_with_a_warning():
    cpu = min(os.sched_getaffinity(0))
    assert _in_a_thread(lambda: (pin_cpus((cpu,)), os.sched_getaffinity(0)))[1] == {cpu}
    assert "refused" in _in_a_thread(lambda: pin_cpus((100000,)))


def test_apply_does_only_what_is_asked_and_returns_the_refusals():
    cpu = min(os.sched_getaffinity(0))
    assert _in_a_thread(lambda: (apply(), os.sched_getscheduler(0)))[1] != os.SCHED_FIFO  # nothing asked
    warnings, affinity = _in_a_thread(lambda: (apply(0, (cpu,)), os.sched_getaffinity(0)))
    assert warnings == [] and affinity == {cpu}
    warnings = _in_a_thread(lambda: apply(1000, (100000,)))
    assert len(warnings) == 2 and "SCHED_FIFO priority 1000 refused" in warnings[0] and "refused" in warnings[1]


def test_mlockall_is_done_or_refused_with_a_warning():
    warning = _in_a_thread(lock_memory)
    assert warning is None or "mlockall" in warning
    if warning is None:  # undo, so the rest of the test run does not keep its memory locked
        import ctypes
        ctypes.CDLL(None).munlockall()


def test_the_garbage_collector_is_paused_in_the_loop_and_restored_after():
    assert gc.isenabled()
    with GcPause():
        assert not gc.isenabled() and gc.get_freeze_count() > 0
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_the_gil_switch_interval_is_set_and_can_be_put_back():
    previous = set_switch_interval(1e-4)
    try:
        assert abs(sys.getswitchinterval() - 1e-4) < 1e-9
    finally:
        set_switch_interval(previous)
    assert sys.getswitchinterval() == previous


SCHED_IDLE = getattr(os, "SCHED_IDLE", 5)


def _cpu_seconds(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _gone(pid: int) -> bool:
    """No such process, or only its exit status left (a parent that never reaps, as PID 1 in a container)."""
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def test_keep_awake_spins_one_idle_priority_process_per_cpu_and_stops_them():
    cpus = tuple(sorted(os.sched_getaffinity(0)))[:2]

    def start_and_look():
        sched_fifo(10)  # the creator may be a realtime thread: the spinners must not spin at that policy
        with KeepAwake(cpus) as awake:
            pids = list(awake.pids)
            time.sleep(0.3)
            looks = {pid: (os.sched_getscheduler(pid), os.sched_getaffinity(pid)) for pid in pids}
            busy = sum(_cpu_seconds(pid) for pid in pids)
        return awake.warnings, looks, busy

    warnings, looks, busy = _in_a_thread(start_and_look)
    assert warnings == []
    # sets do not order (neither {0} < {1} nor {1} < {0}), so compare the pinned CPUs as sorted tuples
    assert sorted(tuple(sorted(a)) for _, a in looks.values()) == [(c,) for c in cpus]
    assert all(policy == SCHED_IDLE for policy, _ in looks.values())
    assert busy > 0.01  # they spin (at idle priority, on a machine that may be busy)
    assert all(not os.path.exists(f"/proc/{pid}") for pid in looks)  # stopped and reaped after the block


def test_a_spinner_stops_when_its_service_dies_without_stopping_it():
    code = ("import os; from services.runtime.realtime import KeepAwake; "
            "a = KeepAwake((0,)).__enter__(); print(a.pids[0], a.warnings, flush=True); os._exit(0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parents[3])
    pid = int(out.stdout.split()[0])
    deadline = time.monotonic() + 10
    while not _gone(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _gone(pid), out.stdout


def test_keep_awake_does_nothing_unasked_and_warns_about_what_it_cannot_do():
    with KeepAwake(()) as awake:
        assert awake.warnings == [] and awake.pids == []
    with KeepAwake((100000,)) as awake:
        assert len(awake.warnings) == 1 and "CPU 100000" in awake.warnings[0]
    with keep_awake(True, ()) as awake:
        assert "needs cpu_affinity" in awake.warnings[0]
    with keep_awake(False, (0,)) as awake:
        assert awake.warnings == [] and awake.pids == []
