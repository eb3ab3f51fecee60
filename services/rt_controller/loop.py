"""One controller tick from raw payloads: the latest RobotState bytes in, RobotEffort bytes out.

`ControlLoop.step(wall_s, payload)` is everything the realtime thread does
between two wake-ups, with the network left outside (the adapter hands in
`try_recv()`'s latest payload and publishes what comes back), so the same code
runs in the service and in the in-process closed-loop tests.

Two clocks (setting `clock`):

- realtime: the adapter calls `step` once per period from its timer; control
  time is the wake-up time (CLOCK_MONOTONIC). A state counts as new when its
  `seq` differs from the last one seen; its age is measured from the tick that
  first saw it. No new state for `stale_timeout_s` -> the core faults.
- lockstep (a sim that steps once per effort): one tick per RobotState whose
  `seq` differs from the last one (a restarted sim starts again at 0, which
  counts as new). Control time advances by the difference of the states'
  `stamp_s` (simulated seconds; a backwards or implausible step counts as one
  period, so the controller's own time never runs backwards). Between states
  the adapter keeps calling `step(wall_s, None)`: staleness is judged on the
  wall clock against the (longer) lockstep timeout, and the fault tick
  publishes one safe-hold effort. A state re-published unchanged (same `seq`:
  the sim is idle, so our effort was lost) is answered by re-sending the last
  effort, at most once per `resend_after_s`.

Payloads are decoded and efforts encoded by the wire's one declaration of each
message (`curvvae_proto.messages`). Undecodable payloads change nothing; they
are counted by reason (`bad_states`, `bad_state_errors`) for the adapter to
report.

The effort's `stamp_s` is the tick's control time (monotonic in realtime,
simulated in lockstep); `seq` counts efforts from 0.

`step` allocates no arrays on the steady path besides the effort's bytes and
never logs or blocks. Never imports zenoh.
"""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np

from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import RobotEffort, RobotState

from .core import FAULT, REPORTED, Controller
from .inputs import Mailbox

__all__ = ["ControlLoop", "StatusBoard", "Status"]

REALTIME, LOCKSTEP = "realtime", "lockstep"
_NEW, _SEEN, _NONE = "new", "seen", "none"  # what a payload was (ControlLoop._receive)


@dataclasses.dataclass
class Status:
    """A consistent copy of what the controller state message and the metrics report."""

    mode: str = "IDLE"
    reason: str = ""
    reason_code: str = ""
    trajectory_id: str = ""
    progress: float = 0.0
    reported: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((len(REPORTED), 7)))  # core's rows
    t_s: float = 0.0
    ticks: int = 0
    stale_faults: int = 0
    have_state: bool = False
    saturated_ticks: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(7, dtype=np.int64))

    # the rows of `reported` (Controller.reported: error, reference, applied effort, measured angles)
    error_rad = property(lambda self: self.reported[0])
    q_cmd_rad = property(lambda self: self.reported[1])
    tau_cmd_nm = property(lambda self: self.reported[2])
    q_rad = property(lambda self: self.reported[3])


class StatusBoard:
    """The loop writes a snapshot after each tick, never waiting: if a reader holds the lock it skips
    that tick's snapshot. Readers get a copy."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._status = Status()

    def write(self, core: Controller) -> None:
        if not self._lock.acquire(blocking=False):
            return
        try:
            s = self._status
            s.mode, s.reason, s.reason_code = core.mode, core.reason, core.reason_code
            s.trajectory_id, s.progress = core.trajectory_id, core.progress
            np.copyto(s.reported, core.reported)
            np.copyto(s.saturated_ticks, core.saturated_ticks)
            s.t_s, s.ticks, s.stale_faults, s.have_state = core.t_s, core.ticks, core.stale_faults, core.have_state
        finally:
            self._lock.release()

    def read(self) -> Status:
        with self._lock:
            s = self._status
            return dataclasses.replace(s, reported=s.reported.copy(), saturated_ticks=s.saturated_ticks.copy())


class ControlLoop:
    def __init__(self, core: Controller, mailbox: Mailbox, *, clock: str = REALTIME,
                 resend_after_s: float = 0.03) -> None:
        if clock not in (REALTIME, LOCKSTEP):
            raise ValueError(f"clock must be {REALTIME!r} or {LOCKSTEP!r}, got {clock!r}")
        self.core = core
        self.mailbox = mailbox
        self.clock = clock
        self.period_s = core.config.period_s
        self.stale_timeout_s = core.config.stale_timeout_s
        self.resend_after_s = resend_after_s
        self.board = StatusBoard()
        # counters, written here only, read by the adapter
        self.states = 0  # new states taken in
        self.bad_states: dict[str, int] = {}  # reason -> count
        self.bad_state_errors: dict[str, str] = {}  # reason -> the last error text
        self.efforts = 0  # efforts produced (= the next effort's seq)
        self.resends = 0
        self._last_seq: int | None = None
        self._state_wall_s = -math.inf  # wall time of the tick that first saw the newest state
        self._last_stamp_s: float | None = None
        self._t_s = 0.0  # lockstep control time
        self._last_effort: bytes | None = None
        self._effort_wall_s = -math.inf
        self._stamp_s = 0.0  # of the newest state

    # -- the tick ----------------------------------------------------------------------------

    def step(self, wall_s: float, payload: bytes | None) -> bytes | None:
        """Take the latest state payload (or None) at wall time `wall_s`; return effort bytes to publish."""
        received = self._receive(payload, wall_s) if payload is not None else _NONE
        if self.clock == REALTIME:
            return self._tick(wall_s, wall_s - self._state_wall_s, wall_s)
        # lockstep
        if received is _NEW:
            return self._tick(self._lockstep_time(self._stamp_s), 0.0, wall_s)
        if received is _SEEN:
            if self._last_effort is not None and wall_s - self._effort_wall_s >= self.resend_after_s:
                self.resends += 1  # the sim re-published the state we answered: our effort was lost
                self._effort_wall_s = wall_s
                return self._last_effort
            return None
        core = self.core
        age = wall_s - self._state_wall_s
        if core.have_state and age >= self.stale_timeout_s and not (core.mode == FAULT and core.fault_kind == "stale"):
            return self._tick(self._t_s, age, wall_s)  # the fault tick: one safe-hold effort
        return None

    def _receive(self, payload: bytes, wall_s: float) -> str:
        """Decode `payload`; a state with a new seq goes to the core. _NEW, _SEEN (the seq last taken) or
        _NONE (undecodable: counted)."""
        try:
            state = RobotState.decode(payload)
        except ProtoError as e:  # garbage changes nothing: counted, reported outside the tick
            reason = e.reason
            self.bad_states[reason] = self.bad_states.get(reason, 0) + 1
            self.bad_state_errors[reason] = str(e)
            return _NONE
        if state.seq == self._last_seq:
            return _SEEN
        self.core.observe(state.q_rad, state.dq_rad_s)
        self._took(state.seq, state.stamp_s, wall_s)
        return _NEW

    def _took(self, seq: int, stamp_s: float, wall_s: float) -> None:
        self._last_seq = seq
        self._stamp_s = stamp_s
        self._state_wall_s = wall_s
        self.states += 1
        self.core.have_state = True

    def _lockstep_time(self, stamp_s: float) -> float:
        last = self._last_stamp_s
        self._last_stamp_s = stamp_s
        if last is None:
            self._t_s = stamp_s
        else:
            d = stamp_s - last
            self._t_s += d if 0.0 < d <= 10.0 * self.period_s else self.period_s
        return self._t_s

    def _tick(self, t_s: float, state_age_s: float, wall_s: float) -> bytes | None:
        core = self.core
        traj = self.mailbox.take()
        if traj is not None:
            core.offer(traj)
        publish = core.tick(t_s, state_age_s)
        self.board.write(core)
        if not publish:
            return None
        # valid by construction (clipped to the limits, finite: the core checked, stamp >= 0), so not checked
        # again here (RobotEffort.trusted, the codec's own path for this; the receiver's decode checks)
        self._last_effort = RobotEffort.trusted(tau_nm=core.tau_nm.copy(), stamp_s=max(t_s, 0.0),
                                                seq=self.efforts).encode()
        self.efforts += 1
        self._effort_wall_s = wall_s
        return self._last_effort
