"""Every installed unit's ExecStart, run the way systemd runs it: ready, watchdog, realtime, SIGTERM.

Scenario: scripts/install.sh installs the units into a temporary tree; each unit's
ExecStart runs with the unit's environment, credentials, limits and (empty) capability
set, a test NOTIFY_SOCKET and WATCHDOG_USEC from its WatchdogSec (tests/deploy/unitrun.py),
in systemd's After= order. The services reach each other only through the router, with
the installed per-service passwords. This file's last test stops them; it runs after the
other deployment test files (pytest's alphabetical order; a later test would start a new
deployment).
"""

from __future__ import annotations

import subprocess
import sys
import time

from tests.services.runtime.helpers import wait_until

from .installed import SERVICES
from .unitrun import proc_limits, thread_policies


def test_every_unit_reports_ready_then_pings_the_watchdog_within_its_interval(deployment):
    """READY=1 once wired (the ordering of the units waits on it), then WATCHDOG=1 at most
    WatchdogSec apart - two pings seen after READY, so the keep-alive is periodic."""
    for service in SERVICES:
        unit = deployment.units[service]
        assert unit.ready(), f"{unit.name} never sent READY=1"
        ready_at = unit.notify.times("READY")[0]
        interval = unit.watchdog_s
        assert interval, f"{unit.name} has no WatchdogSec="
        pings = wait_until(lambda: _two_pings_after(unit, ready_at), timeout_s=2.5 * interval, poll_s=0.1)
        gaps = [pings[0] - ready_at, pings[1] - pings[0]]
        assert max(gaps) < interval, f"{unit.name}: watchdog gaps {gaps} s exceed WatchdogSec={interval} s"


def _two_pings_after(unit, t: float) -> list[float] | None:
    pings = [p for p in unit.notify.times("WATCHDOG") if p > t]
    return pings[:2] if len(pings) >= 2 else None


def _fifo_allowed(unit, priority: int) -> bool:
    """Whether a process started exactly like the controller may take SCHED_FIFO here."""
    probe = ("import os\ntry:\n    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(%d))\n"
             "    print('granted')\nexcept OSError:\n    print('refused')\n" % priority)
    out = subprocess.run([*unit.privilege_prefix(), sys.executable, "-c", probe], capture_output=True, text=True,
                         preexec_fn=unit.preexec(), timeout=30)
    return out.stdout.strip() == "granted"


def test_controller_asks_for_its_realtime_settings_and_runs_on_with_a_warning_where_refused(deployment):
    """The unit names the request (CURVVAE_RT_PRIORITY, CURVVAE_MLOCKALL) next to the limits
    that permit it. Where the host grants SCHED_FIFO to a process set up like this one, the
    loop thread runs FIFO; where it refuses (no CAP_SYS_NICE, an RLIMIT_RTPRIO the host
    will not raise), the controller still started and says why in its journal."""
    unit = deployment.units["rt_controller"]
    env = unit.environment()
    priority = int(env["CURVVAE_RT_PRIORITY"])
    assert priority > 0 and env["CURVVAE_MLOCKALL"] == "true"
    assert int(unit.unit.value("Service", "LimitRTPRIO")) >= priority, "LimitRTPRIO must permit the priority asked"
    assert unit.unit.value("Service", "LimitMEMLOCK") == "infinity"
    assert unit.unit.value("Service", "RestrictRealtime") == "no"
    assert not unit.unit.has("Service", "CPUSchedulingPolicy"), "FIFO for every thread, and no start where refused"

    pid = unit.proc.pid
    log = unit.log_path.read_text()
    fifo_threads = [t for t, policy in thread_policies(pid).items() if policy == 1]
    if _fifo_allowed(unit, priority):
        assert len(fifo_threads) == 1, f"exactly the loop thread runs FIFO, not {fifo_threads}"
        assert "SCHED_FIFO priority" not in log
    else:
        assert fifo_threads == []
        assert f"SCHED_FIFO priority {priority} refused" in log and "rt_controller ready" in log
        assert unit.alive() and unit.ready()
    memlock = proc_limits(pid)["Max locked memory"]
    if memlock == "unlimited":
        assert "mlockall refused" not in log
    else:
        assert "mlockall refused" in log, f"RLIMIT_MEMLOCK is {memlock} here, so mlockall must be refused and said"


def test_every_unit_stops_cleanly_on_sigterm_dependents_first(lab):
    """SIGTERM in systemd's stop order (planner first, the router last): each unit says
    STOPPING=1 and exits 0 well within its TimeoutStopSec."""
    deployment = lab.stopped()
    try:
        for service in reversed(SERVICES):
            unit = deployment.units[service]
            t0 = time.monotonic()
            code = unit.stop()
            took = time.monotonic() - t0
            assert code == 0, f"{unit.name} exited with {code} on SIGTERM:\n{unit.log_tail()}"
            assert took < unit.stop_timeout_s / 2, f"{unit.name} took {took:.1f} s to stop"
            assert unit.notify.times("STOPPING"), f"{unit.name} never sent STOPPING=1"
    finally:
        deployment.close()
