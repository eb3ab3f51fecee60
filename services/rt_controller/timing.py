"""The loop's clock: absolute deadlines on CLOCK_MONOTONIC, sleep-then-spin, overruns; tick statistics.

`LoopTimer.wait()` returns at the next deadline of a fixed grid
(start + k·period, never "now + period", so lateness never accumulates): it
sleeps until `spin_tail` before the deadline (the kernel's wake-up is late by
tens of µs to a millisecond), then spins on the clock for the rest. A tick
whose work runs past the next deadline is an *overrun*: the next `wait`
notices it on entry, counts it, drops the grid points that were missed
entirely, and runs at once.

`LoopStats` keeps the last ticks' period, wake latency (wake − deadline) and
compute time in preallocated ring buffers. The loop thread is the only writer
(`record`, no allocation); other threads read copies (`since`, `window`) to
publish statistics and metrics.

Never allocates or logs in `wait`/`record`; never imports zenoh.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

__all__ = ["LoopTimer", "LoopStats"]


class LoopStats:
    """Ring buffers of the last `size` ticks (µs). NaN latency = not measured (lockstep)."""

    def __init__(self, size: int = 8192) -> None:
        self.size = size
        self.period_us = np.full(size, np.nan)
        self.latency_us = np.full(size, np.nan)
        self.compute_us = np.full(size, np.nan)
        self.count = 0  # ticks recorded so far; slot = count % size

    def record(self, period_us: float, latency_us: float, compute_us: float) -> None:
        i = self.count % self.size
        self.period_us[i] = period_us
        self.latency_us[i] = latency_us
        self.compute_us[i] = compute_us
        self.count += 1

    def since(self, cursor: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """(new cursor, periods, latencies, computes) recorded after `cursor` (at most `size`; copies)."""
        end = self.count
        start = max(cursor, end - self.size + 1)  # the slot being written next may be half-done: skip it
        idx = np.arange(start, end) % self.size
        return end, self.period_us[idx], self.latency_us[idx], self.compute_us[idx]

    def window(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The last `n` ticks' (periods, latencies, computes)."""
        _, p, l, c = self.since(self.count - n)
        return p, l, c


class LoopTimer:
    """Fixed-rate wake-ups on an absolute grid, with a spin tail and overrun counting."""

    def __init__(self, period_s: float, spin_tail_s: float = 0.0005, *,
                 clock: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        if not 0 <= spin_tail_s <= period_s:
            raise ValueError(f"spin_tail_s must be in [0, period_s], got {spin_tail_s!r}")
        self.period_ns = int(round(period_s * 1e9))
        self.spin_tail_ns = int(round(spin_tail_s * 1e9))
        self._clock, self._sleep = clock, sleep
        self.deadline_ns = 0
        self.last_wake_ns = 0
        self.overruns = 0  # ticks that ran past the next deadline
        self.missed = 0  # grid points skipped entirely because of overruns
        self.ticks = 0
        self.latency_ns = 0  # of the last wake-up
        self.period_ns_last = 0  # wake-to-wake of the last tick (0 for the first)

    def start(self) -> None:
        """The first deadline is one period from now."""
        now = self._clock()
        self.deadline_ns = now + self.period_ns
        self.last_wake_ns = 0

    def wait(self) -> int:
        """Block until the next deadline; return the wake-up time (ns on the timer's clock)."""
        clock = self._clock
        now = clock()
        deadline = self.deadline_ns
        if now > deadline:
            # the previous tick ran into this slot: run now, and drop slots missed entirely
            self.overruns += 1
            skipped = (now - deadline) // self.period_ns
            if skipped:
                self.missed += skipped
                deadline += skipped * self.period_ns
        else:
            remaining = deadline - now - self.spin_tail_ns
            if remaining > 0:
                self._sleep(remaining * 1e-9)
            while clock() < deadline:
                pass
        wake = clock()
        self.latency_ns = wake - deadline
        self.period_ns_last = wake - self.last_wake_ns if self.last_wake_ns else 0
        self.last_wake_ns = wake
        self.deadline_ns = deadline + self.period_ns
        self.ticks += 1
        return wake
