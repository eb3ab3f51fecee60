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
- `KeepAwake(cpus)`: an idle-priority spinning child process per CPU, so the
  loop's CPU never halts between periods. On a virtual machine a halted vCPU
  wakes late and cold: the user-space stand-in for the kernel's `idle=poll`,
  for the `keep_cpu_awake` setting.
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
import select
import signal
import sys
import time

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


# A spinner: a child process, so its loop never holds the service's GIL. It starts at SCHED_OTHER (set
# explicitly: a child inherits its parent's policy, and a SCHED_FIFO spinner would freeze the CPU), pins
# itself, becomes SCHED_IDLE, and only then spins: any other thread, SCHED_OTHER included, preempts it at
# once, so it only ever takes time nobody wants. It says "spinning" (or why not) on its stdout, a pipe to
# the parent, and stops when killed or when its parent is gone (it then has another parent).
_SPIN = """
import os, sys
cpu, parent = int(sys.argv[1]), int(sys.argv[2])
try:
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    if os.sched_getscheduler(0) != os.SCHED_IDLE:
        raise OSError("the policy did not change")
except (OSError, ValueError, OverflowError) as e:
    print(getattr(e, "strerror", None) or e, flush=True)
    sys.exit(1)
print("spinning", flush=True)
while os.getppid() == parent:
    for _ in range(100_000):
        pass
"""
_START_TIMEOUT_S = 5.0  # a Python start-up on a busy machine; the loop has not started yet


class KeepAwake:
    """`with KeepAwake(cpus) as awake:` one idle-priority (SCHED_IDLE) spinning process per CPU in `cpus`,
    so those CPUs never halt between a loop's periods. `awake.warnings`: what could not be done (a CPU
    that does not exist or refuses); the service runs without it. `awake.pids`: the spinners running.
    `KeepAwake(())` does nothing."""

    def __init__(self, cpus: tuple[int, ...]) -> None:
        self.cpus = tuple(cpus)
        self.warnings: list[str] = []
        self.pids: list[int] = []

    def __enter__(self) -> KeepAwake:
        starting = []
        for cpu in self.cpus:
            try:
                starting.append((cpu, *_spawn(cpu)))
            except OSError as e:
                self.warnings.append(f"keeping CPU {cpu} awake refused ({e.strerror or e}): it may idle")
        deadline = time.monotonic() + _START_TIMEOUT_S
        for cpu, pid, out in starting:
            answer = _read_line(out, deadline)
            os.close(out)
            if answer == "spinning":
                self.pids.append(pid)
            else:
                _stop(pid)
                self.warnings.append(f"keeping CPU {cpu} awake refused ({answer or 'no answer from the spinner'}): "
                                     "it may idle")
        return self

    def __exit__(self, *exc) -> None:
        while self.pids:
            _stop(self.pids.pop())


def _spawn(cpu: int) -> tuple[int, int]:
    """A spinner for `cpu`: its pid and the read end of its stdout."""
    read, write = os.pipe()
    try:
        pid = os.posix_spawn(sys.executable, [sys.executable, "-I", "-S", "-c", _SPIN, str(cpu), str(os.getpid())],
                             os.environ, file_actions=[(os.POSIX_SPAWN_DUP2, write, 1)],
                             scheduler=(os.SCHED_OTHER, os.sched_param(0)), setsigmask=(),
                             setsigdef=(signal.SIGINT, signal.SIGTERM))
    except BaseException:
        os.close(read)
        raise
    finally:
        os.close(write)
    return pid, read


def _read_line(fd: int, deadline: float) -> str:
    """The first line written to `fd` before `deadline` (without its newline), or what came before EOF."""
    got = b""
    while b"\n" not in got:
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        chunk = os.read(fd, 256) if ready else b""
        if not chunk:
            break
        got += chunk
    return got.split(b"\n", 1)[0].decode(errors="replace").strip()


def _stop(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    os.waitpid(pid, 0)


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
