"""The controller's Zenoh side and its two threads.

  <prefix>/robot/state            subscriber, RingChannel(1): the loop takes the latest with try_recv()
  <prefix>/controller/trajectory  subscriber, RingChannel(16): housekeeping decodes and checks each one
  <prefix>/controller/hold        subscriber, RingChannel(4): housekeeping decodes a HoldCommand and asks
                                  the core to hold (`Controller.request_hold`, taken at the next tick)
  <prefix>/robot/effort           publisher (express, real-time priority, drop under congestion)
  <prefix>/controller/state       publisher, ControllerState at status_rate_hz

The loop thread (`start`) runs `loop.ControlLoop.step` either on its own
`timing.LoopTimer` (clock "realtime") or once per new robot state (clock
"lockstep"). It applies the realtime options to itself (realtime.py) after the
session's threads exist, pauses the garbage collector, and does nothing but
try_recv -> step -> put and a few stores into preallocated statistics.

Housekeeping (`service`, called by main every few ms on the main thread) does
everything that may allocate, lock, log or block: trajectory intake, events
(mode changes, refusals; rejects at most once per second per code with the
count), the ControllerState message, and the Prometheus metrics.

Bad input never moves the robot: an undecodable state is ignored by the loop,
a refused trajectory never reaches it. Callbacks: none (channels only), so
nothing here can hang at exit once `close` has undeclared the subscribers.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np
import zenoh

from curvvae_proto.keys import KEYS, Keys
from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import ControllerState, HoldCommand
from services.runtime.events import RejectLimiter
from services.runtime import realtime
from services.runtime.realtime import GcPause
from services.runtime.session import undeclare_all

from .config import RtControllerSettings
from .core import FAULT
from .inputs import Refusal, TrajectoryIntake
from .loop import LOCKSTEP, ControlLoop
from .metrics import RtControllerMetrics
from .timing import LoopStats, LoopTimer

log = logging.getLogger(__name__)

_INTAKE_PER_CALL = 16  # trajectories handled per housekeeping call (the ring holds 16)


class RtControllerAdapter:
    def __init__(self, session: Any, loop: ControlLoop, intake: TrajectoryIntake, events: Any,
                 metrics: RtControllerMetrics, settings: RtControllerSettings, keys: Keys = KEYS) -> None:
        self.loop, self.intake, self.events, self.metrics, self.settings = loop, intake, events, metrics, settings
        self.stats = LoopStats()
        self.timer = LoopTimer(settings.period_s, settings.spin_tail_us * 1e-6)
        self.crashed: BaseException | None = None
        # housekeeping runs right after a tick, in the loop's idle time: a Python thread that wakes at
        # an arbitrary moment takes the GIL from a tick every switch interval, which triples a tick's
        # compute time (docs/benchmarks.md, "Realtime settings on one machine")
        self._idle = threading.Event()
        self._idle_every = max(1, int(round(0.005 * settings.rate_hz)))
        self.heartbeat_s = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._notes: list[tuple[str, str, str]] = []  # (level, code, message) from the loop thread's start-up
        self._limiter = RejectLimiter(settings.reject_event_interval_s)
        self._last_reject: dict[str, tuple[str, dict]] = {}
        self._reported_bad: dict[str, int] = {}
        self._prev: dict[str, Any] = {"overruns": 0, "missed": 0, "states": 0, "resends": 0, "ticks": 0,
                                      "stale": 0, "saturated": np.zeros(7, dtype=np.int64)}
        self._stats_cursor = 0
        # every tick's timing, kept only when asked for (collected here, outside the tick)
        self._timing_log: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = (
            [] if settings.timing_record_path is not None else None)
        self._status_seq = 0
        self._status_period_s = 1.0 / settings.status_rate_hz
        self._next_status_s = 0.0
        self._declared: list[Any] = []
        self._state_sub = self._declare(session.declare_subscriber(keys.robot_state, zenoh.handlers.RingChannel(1)))
        self._traj_sub = self._declare(session.declare_subscriber(keys.controller_trajectory,
                                                                  zenoh.handlers.RingChannel(_INTAKE_PER_CALL)))
        self._hold_sub = self._declare(session.declare_subscriber(keys.controller_hold, zenoh.handlers.RingChannel(4)))
        self._effort_pub = self._declare(session.declare_publisher(
            keys.robot_effort, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME,
            express=True))
        self._status_pub = self._declare(session.declare_publisher(keys.controller_state))

    def _declare(self, entity: Any) -> Any:
        self._declared.append(entity)
        return entity

    # -- life ------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="rt-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def close(self) -> None:
        self.stop()
        if self._timing_log is not None:
            self._metrics()  # the last ticks' timing
            self._write_timing(self.settings.timing_record_path)
        undeclare_all(self._declared)
        self._declared = []

    def _write_timing(self, path) -> None:
        parts = self._timing_log or [(np.zeros(0), np.zeros(0), np.zeros(0))]
        arrays = {name: np.concatenate([p[k] for p in parts]) for k, name in
                  enumerate(("period_us", "latency_us", "compute_us"))}
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, rate_hz=np.float64(self.settings.rate_hz), overruns=np.int64(self.timer.overruns),
                 missed=np.int64(self.timer.missed), **arrays)
        tmp.replace(path)
        log.info("wrote %d ticks' timing to %s", len(arrays["period_us"]), path)

    def healthy(self) -> bool:
        """For the systemd watchdog: the loop thread runs and made progress in the last second."""
        alive = self._thread is not None and self._thread.is_alive()
        return alive and self.crashed is None and time.monotonic() - self.heartbeat_s < 1.0

    # -- the loop thread -------------------------------------------------------------------

    def _run(self) -> None:
        s = self.settings
        for warning in realtime.apply(s.rt_priority, s.cpu_affinity, s.mlockall):
            log.warning("%s", warning)
            self._notes.append(("warning", "realtime_option_refused", warning))
        try:
            with GcPause():
                if self.loop.clock == LOCKSTEP:
                    self._run_lockstep()
                else:
                    self._run_realtime()
        except BaseException as e:  # a bug: stop publishing (the robot's watchdog brakes) and say so
            self.crashed = e
            log.exception("the control loop crashed")

    def _run_realtime(self) -> None:
        timer, stats, stop = self.timer, self.stats, self._stop
        sub, pub, step = self._state_sub, self._effort_pub, self.loop.step
        clock = time.monotonic_ns
        nan = math.nan
        idle, every, ticks = self._idle, self._idle_every, 0
        timer.start()
        while not stop.is_set():
            wake = timer.wait()
            sample = sub.try_recv()
            out = step(wake * 1e-9, sample.payload.to_bytes() if sample is not None else None)
            if out is not None:
                pub.put(out)
            done = clock()
            period = timer.period_ns_last
            stats.record(period * 1e-3 if period else nan, timer.latency_ns * 1e-3, (done - wake) * 1e-3)
            self.heartbeat_s = done * 1e-9
            ticks += 1
            if ticks % every == 0:
                idle.set()

    def _run_lockstep(self) -> None:
        stats, stop, loop = self.stats, self._stop, self.loop
        sub, pub, step = self._state_sub, self._effort_pub, loop.step
        clock = time.monotonic_ns
        poll_s = self.settings.lockstep_poll_us * 1e-6
        nan = math.nan
        last_tick = 0
        while not stop.is_set():
            sample = sub.try_recv()
            now = clock()
            efforts = loop.efforts
            out = step(now * 1e-9, sample.payload.to_bytes() if sample is not None else None)
            if out is not None:
                pub.put(out)
            if loop.efforts != efforts:  # a tick ran (not a re-send)
                done = clock()
                stats.record((now - last_tick) * 1e-3 if last_tick else nan, nan, (done - now) * 1e-3)
                last_tick = now
                self._idle.set()
            if sample is None:
                time.sleep(poll_s)
            self.heartbeat_s = now * 1e-9

    # -- housekeeping (main thread) --------------------------------------------------------

    def wait_idle(self, timeout_s: float) -> None:
        """Block until the loop has just finished a tick (or `timeout_s`), the moment to do housekeeping."""
        self._idle.wait(timeout_s)
        self._idle.clear()

    def service(self) -> None:
        """Everything that must stay out of the tick; call every few milliseconds."""
        now = time.monotonic()
        while self._notes:
            level, code, message = self._notes.pop(0)
            self.events.emit(level, code, message, {})
        self._intake()
        self._holds()
        self._core_events()
        self._bad_states()
        for code, count in self._limiter.due().items():
            message, details = self._last_reject[code]
            # details as a dict: a refusal's details may have keys of emit's own (a violation's "code")
            self.events.emit(self.events.REJECT, code, f"{count} more since the last report; latest: {message}",
                             {**details, "count": count})
        self._metrics()
        if now >= self._next_status_s:
            self._next_status_s = max(self._next_status_s + self._status_period_s, now)
            self._publish_status(now)

    def _reject(self, code: str, message: str, details: dict, count: int = 1) -> None:
        self._last_reject[code] = (message, details)
        n = self._limiter.offer(code, count)
        if n is not None:
            self.events.emit(self.events.REJECT, code, message if n == 1 else f"{message} ({n} since the last report)",
                             {**details, "count": n})

    def _intake(self) -> None:
        for _ in range(_INTAKE_PER_CALL):
            sample = self._traj_sub.try_recv()
            if sample is None:
                return
            outcome = self.intake.receive(sample.payload.to_bytes())
            if isinstance(outcome, Refusal):
                if outcome.code == "bad_trajectory":
                    self.metrics.bad_messages.labels("trajectory", outcome.reason).inc()
                self.metrics.trajectories.labels(outcome.code).inc()
                self._reject(outcome.code, outcome.message, outcome.details)

    def _holds(self) -> None:
        """A hold request from the operator: the core holds at its next tick (a FAULT stays a FAULT)."""
        while (sample := self._hold_sub.try_recv()) is not None:
            payload = sample.payload.to_bytes()
            try:
                command = HoldCommand.decode(payload)
            except ProtoError as e:
                self.metrics.bad_messages.labels("hold", "malformed").inc()
                self._reject("bad_hold_command", f"undecodable hold command ({len(payload)} bytes) ignored: {e}",
                             {"bytes": len(payload)})
                continue
            self.loop.core.request_hold(command.reason)
            self.events.accept("hold_received", f"hold requested: {command.reason}",
                               command_id=command.command_id)

    def _core_events(self) -> None:
        queue = self.loop.core.events
        while queue:
            level, code, message, details = queue.popleft()
            if level == "warning":  # a refusal decided in the tick
                self.metrics.trajectories.labels(code).inc()
                self._reject(code, message, details)
                continue
            if code == "tracking":
                self.metrics.trajectories.labels("accepted").inc()
            if level == "error" and details.get("mode") == FAULT:
                self.metrics.faults.labels(code).inc()
            self.events.emit(level, code, message, details)

    def _bad_states(self) -> None:
        loop = self.loop
        for reason, count in list(loop.bad_states.items()):
            delta = count - self._reported_bad.get(reason, 0)
            if delta > 0:
                self._reported_bad[reason] = count
                self.metrics.bad_messages.labels("robot_state", reason).inc(delta)
                error = loop.bad_state_errors.get(reason, "")
                self._reject("bad_robot_state", f"undecodable robot state ignored ({reason}): {error}",
                             {"reason": reason}, delta)

    def _metrics(self) -> None:
        m, loop, timer, prev = self.metrics, self.loop, self.timer, self._prev
        self._stats_cursor, periods, latencies, computes = self.stats.since(self._stats_cursor)
        if self._timing_log is not None:
            self._timing_log.append((periods, latencies, computes))
        for p in periods[np.isfinite(periods)]:
            m.loop_period.observe(p * 1e-6)
        for x in latencies[np.isfinite(latencies)]:
            m.wake_latency.observe(max(x, 0.0) * 1e-6)
        for c in computes[np.isfinite(computes)]:
            m.tick_compute.observe(c * 1e-6)
        status = loop.board.read()
        for name, value, counter in (("overruns", timer.overruns, m.overruns), ("missed", timer.missed, m.missed_ticks),
                                     ("states", loop.states, m.states), ("resends", loop.resends, m.resends),
                                     ("ticks", status.ticks, m.ticks), ("stale", status.stale_faults,
                                                                        m.watchdog_trips)):
            if value > prev[name]:
                counter.inc(value - prev[name])
                prev[name] = value
        for d, child in zip(status.saturated_ticks - prev["saturated"], m.effort_saturated_j):
            if d > 0:
                child.inc(int(d))
        prev["saturated"] = status.saturated_ticks
        m.mode.state(status.mode)
        for j in range(7):
            m.tracking_error_j[j].set(float(status.error_rad[j]))
            m.effort_j[j].set(float(status.tau_cmd_nm[j]))

    def _publish_status(self, now: float) -> None:
        status = self.loop.board.read()
        periods, _, _ = self.stats.window(max(1, int(self.settings.rate_hz)))
        periods = periods[np.isfinite(periods)]
        if len(periods):
            p50, p99 = np.percentile(periods, (50, 99))
            pmax = float(periods.max())
        else:
            p50 = p99 = pmax = 0.0
        try:
            msg = ControllerState(
                mode=status.mode, reason=status.reason[:4096], trajectory_id=status.trajectory_id[:128],
                progress=min(max(status.progress, 0.0), 1.0), tracking_error_rad=status.error_rad,
                q_cmd_rad=status.q_cmd_rad, tau_cmd_nm=status.tau_cmd_nm, loop_period_us_p50=float(p50),
                loop_period_us_p99=float(p99), loop_period_us_max=pmax, overruns=self.timer.overruns,
                stamp_s=now, seq=self._status_seq)
            self._status_pub.put(msg.encode())
            self._status_seq += 1
        except Exception as e:  # never let reporting take the controller down
            log.warning("controller state not published: %s", e)
