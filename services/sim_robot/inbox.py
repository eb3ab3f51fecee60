"""The hand-over of validated efforts from the network threads (the adapter) to the physics loop."""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable

import numpy as np

__all__ = ["Effort", "EffortInbox"]


@dataclasses.dataclass(frozen=True)
class Effort:
    tau_nm: np.ndarray  # (7,), read-only
    seq: int
    arrival_s: float  # time.monotonic() when it was handed over


class EffortInbox:
    """Hands validated efforts from network threads to the physics loop.

    Free mode reads `latest()` (latest wins, lock-free for the reader). Lockstep (`fifo=True`) takes
    every effort in order with `next()`; a publisher far faster than the sim overflows `capacity`
    and the oldest are dropped (counted).
    """

    def __init__(self, *, fifo: bool, capacity: int = 256, clock: Callable[[], float] = time.monotonic) -> None:
        self.fifo, self.capacity, self._clock = fifo, capacity, clock
        self._cond = threading.Condition()
        self._queue: collections.deque[Effort] = collections.deque()
        self._latest: Effort | None = None
        self.received = 0
        self.dropped = 0

    def put(self, tau_nm: np.ndarray, seq: int) -> None:
        effort = Effort(tau_nm, seq, self._clock())
        with self._cond:
            self._latest = effort  # one reference store: the free loop reads it without the lock
            self.received += 1
            if self.fifo:
                if len(self._queue) >= self.capacity:
                    self._queue.popleft()
                    self.dropped += 1
                self._queue.append(effort)
                self._cond.notify()

    def latest(self) -> Effort | None:
        return self._latest

    def next(self, timeout_s: float) -> Effort | None:
        """The oldest effort not yet taken, waiting up to `timeout_s`; None if none came."""
        with self._cond:
            if not self._queue and not self._cond.wait_for(lambda: self._queue, timeout_s):
                return None
            return self._queue.popleft()
