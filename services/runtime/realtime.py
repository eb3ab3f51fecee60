"""Operating-system settings for the loop thread: SCHED_FIFO, CPU affinity, mlockall, gc, GIL hand-off.

All optional and never required: each one that the OS refuses (no
CAP_SYS_NICE / rtprio limit, a CPU that does not exist, RLIMIT_MEMLOCK) is
returned as a warning line and the loop runs without it.

- `sched_fifo(priority)` and `pin_cpus(cpus)` act on the *calling thread*
  (Linux: pid 0 = this thread), and threads started later inherit them: call
  them from the loop thread after the Zenoh session (and its threads) exist, so
  a spinning loop's policy never reaches Zenoh's threads. (The services' own
  `io_rt_priority` is the deliberate opposite: a lower FIFO priority set on the
  main thread *before* the session, which Zenoh's threads then inherit.)
- `apply(priority, cpus, mlock)`: the options asked for, in one call, with the
  warnings of those refused.
- `KeepAwake(cpus)`: an idle-priority spinning thread per CPU (C, no GIL), so
  the loop's CPU never halts between periods. On this project's virtual
  machines a halted vCPU wakes late and cold: the user-space stand-in for the
  kernel's `idle=poll`, for the `keep_cpu_awake` setting.
- `lock_memory()` is process-wide (mlockall(MCL_CURRENT | MCL_FUTURE)): no page
  fault in the loop.
- `GcPause`: gc.freeze() what exists (it is never collected again, so a
  collection never walks it) and gc.disable() while the loop runs. Process-
  wide: other threads' cyclic garbage waits until the loop stops; the steady
  state creates none.
- `set_switch_interval(s)`: how long another Python thread may hold the GIL
  before the waking loop thread gets it (CPython's default is 5 ms, more than
  two periods).

Never imports zenoh.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys

from curvvae import native

__all__ = ["apply", "KeepAwake", "keep_awake", "sched_fifo", "pin_cpus", "lock_memory", "set_switch_interval", "GcPause"]

_MCL_CURRENT, _MCL_FUTURE = 1, 2


def sched_fifo(priority: int) -> str | None:
    """SCHED_FIFO at `priority` (1..99) for the calling thread; a warning if refused, None if done."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as e:
        return (f"SCHED_FIFO priority {priority} refused ({getattr(e, 'strerror', None) or e}): running "
                "without a realtime policy (grant CAP_SYS_NICE or an rtprio limit, e.g. LimitRTPRIO= in the unit)")
    return None


def pin_cpus(cpus: tuple[int, ...]) -> str | None:
    """Run the calling thread on `cpus` only; a warning if refused."""
    try:
        os.sched_setaffinity(0, set(cpus))
    except (OSError, AttributeError, ValueError) as e:
        return f"CPU affinity {list(cpus)} refused ({getattr(e, 'strerror', None) or e}): running unpinned"
    return None


def lock_memory() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE); a warning if refused."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            err = ctypes.get_errno()
            return (f"mlockall refused ({os.strerror(err)}): memory may page (raise RLIMIT_MEMLOCK, e.g. "
                    "LimitMEMLOCK=infinity in the unit)")
    except (OSError, AttributeError) as e:
        return f"mlockall unavailable ({e}): memory may page"
    return None


def apply(priority: int = 0, cpus: tuple[int, ...] = (), mlock: bool = False) -> list[str]:
    """The realtime options asked for (0 / () / False: not asked), for the calling thread; the warnings
    of those refused (none are errors: the service runs without them)."""
    results = []
    if priority:
        results.append(sched_fifo(priority))
    if cpus:
        results.append(pin_cpus(cpus))
    if mlock:
        results.append(lock_memory())
    return [w for w in results if w]


class KeepAwake:
    """`with KeepAwake(cpus) as awake:` one idle-priority (SCHED_IDLE) spinning thread per CPU in `cpus`,
    so those CPUs never halt between a loop's periods (see _awake.c). `awake.warnings`: what could not
    be done (a CPU that does not exist or refuses); the service runs without it. `KeepAwake(())`
    does nothing. Asking for CPUs without the native module built raises NativeUnavailable."""

    def __init__(self, cpus: tuple[int, ...]) -> None:
        self.cpus = tuple(cpus)
        self.warnings: list[str] = []
        self._handles: list[int] = []

    def __enter__(self) -> KeepAwake:
        if not self.cpus:
            return self
        awake = native.require("services.runtime._awake", "keep_cpu_awake")
        self._stop = awake.stop
        for cpu in self.cpus:
            try:
                self._handles.append(awake.start(cpu))
            except (OSError, ValueError) as e:
                self.warnings.append(f"keeping CPU {cpu} awake refused ({getattr(e, 'strerror', None) or e}): "
                                     "it may idle")
        return self

    def __exit__(self, *exc) -> None:
        while self._handles:
            self._stop(self._handles.pop())


def keep_awake(enabled: bool, cpus: tuple[int, ...]) -> KeepAwake:
    """The `keep_cpu_awake` setting: KeepAwake on the loop's CPUs, or nothing (a warning when it cannot
    tell which CPUs)."""
    awake = KeepAwake(cpus if enabled else ())
    if enabled and not cpus:
        awake.warnings.append("keep_cpu_awake needs cpu_affinity (the CPUs to keep awake): not done")
    return awake


def set_switch_interval(seconds: float) -> float:
    """Set CPython's GIL switch interval; returns the previous one."""
    previous = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    return previous


class GcPause:
    """`with GcPause():` freeze what exists and keep the collector off; restored on exit."""

    def __enter__(self) -> GcPause:
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        return self

    def __exit__(self, *exc: object) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()
