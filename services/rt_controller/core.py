"""The controller's state machine: measured state + trajectories in, one applied effort per tick out.

Modes (`CONTROLLER_MODES`):

    IDLE      holding the pose found at start-up (no trajectory run yet)
    TRACKING  following a trajectory the paper's way (interpolation.py) with the effort law of pid.py
              (per-joint PID scaled by M(q), gravity feed-forward)
    HOLD      holding still: at the end of a trajectory, when told to, after a path-tolerance
              violation, or after a fault cleared
    FAULT     stale robot state (safe hold, below), or an implausible measured state
              (angles beyond the limits, speeds above the fault threshold: holds where it is)

Every path into holding, FAULT included, goes through `_enter_hold`; it decides
the hold pose, keeps the effort bumpless and records why.

Safe hold (FAULT on stale state). Without fresh state there is nothing to feed
back, and acting on old errors or old velocities could inject energy. So the
safe hold is the gravity feed-forward at the last known good angles, clipped
to the effort limits, with no P, I or D (the integral is reset). It holds a
resting arm in place on an accurate model; it does not brake a moving one
(the robot's own effort watchdog and brakes are the layer below). When fresh
state returns, the controller holds the *current* measured pose (HOLD, no
jump: reference = measured angles, integral zero).

New trajectories (`offer`) are picked up at the next tick: refused in FAULT or
before any state, or when the speed from the measured angles to waypoint 0
exceeds a limit (the position and waypoint-to-waypoint checks ran before,
off the loop: safety.check_trajectory). An accepted one replaces whatever was
running, starting from the measured angles with a bumpless PID. A refusal
leaves the current motion or hold untouched.

The steady tick — nothing but time moved on — runs in C (fasttick.py: the same
steps on the same arrays); `tick` falls back to the numpy steps below for every
transition and where the C library is unavailable.

`tick` never allocates arrays, logs or blocks: events are appended, as
`(level, code, message, details)`, to `events` (a bounded deque) for a non-
realtime thread to publish. Strings are only built on the rare transitions.
Never imports zenoh.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import numpy as np

from curvvae.native import NativeUnavailable
from curvvae.robot.gen3 import GEN3_LIMITS, JointLimits
from curvvae_proto.messages import CONTROLLER_MODES

from .config import RtControllerSettings
from .dynamics import ArmDynamics
from .fasttick import OK as KERNEL_OK, TickKernel
from .interpolation import PreparedTrajectory, WaypointFollower
from .pid import JointPid, PidGains
from .safety import StateCheck, Violation, check_start

__all__ = ["ControllerConfig", "Controller", "IDLE", "TRACKING", "HOLD", "FAULT", "MODES"]

IDLE, TRACKING, HOLD, FAULT = CONTROLLER_MODES
MODES = CONTROLLER_MODES

# Controller.reported's rows, in order
REPORTED = ("error_rad", "q_ref_rad", "tau_nm", "q_rad")

# where _enter_hold puts the reference
_AT_END, _AT_ACTUAL, _SAFE = "end", "actual", "safe"

INFO, WARNING, ERROR = "info", "warning", "error"  # EventLog levels: accept, reject, fault


def _service_default(name: str):
    """The service's default of setting `name` (config.py declares every default once)."""
    return RtControllerSettings.__dataclass_fields__[name].default


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """What the state machine needs; built from the service settings (main.controller_config) or directly in
    tests. Every default is the service's (config.RtControllerSettings), read from its declaration."""

    gains: PidGains
    limits: JointLimits = GEN3_LIMITS
    period_s: float = 1.0 / _service_default("rate_hz")
    stale_timeout_s: float = _service_default("stale_timeout_s")  # no new state for this long (wall-clock) -> FAULT
    path_tolerance_rad: float = _service_default("path_tolerance_rad")  # |reference - measured| beyond -> HOLD; 0 = off
    state_position_tolerance_rad: float = _service_default("state_position_tolerance_rad")  # beyond a limit -> FAULT
    state_velocity_fault_rad_s: float = _service_default("state_velocity_fault_rad_s")  # measured speed above -> FAULT

    def __post_init__(self) -> None:
        if self.gains.n_joints != len(self.limits.names):
            raise ValueError(f"{self.gains.n_joints} PID gains for {len(self.limits.names)} joints")
        for name in ("period_s", "stale_timeout_s", "state_velocity_fault_rad_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("path_tolerance_rad", "state_position_tolerance_rad"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")


class Controller:
    """One instance per loop. Call `observe` on each new state, `offer`/`request_hold` as
    commands arrive, then `tick` once per period; publish `tau_nm` when it returns True."""

    def __init__(self, config: ControllerConfig, dynamics: ArmDynamics, native: bool = True) -> None:
        self.config = config
        self.limits = config.limits
        self.dynamics = dynamics  # g(q) and M(q) from Pinocchio, for this thread only
        self.pid = JointPid(config.gains)
        self.follower = WaypointFollower(len(config.limits.names))
        self.state_check = StateCheck(config.limits, config.state_position_tolerance_rad,
                                      config.state_velocity_fault_rad_s)
        n = len(config.limits.names)
        # measured, reference, error and command: preallocated, read by the loop after each tick. The
        # four the status reports are rows of one block (`reported`), copied in one go (loop.StatusBoard).
        self.reported = np.zeros((len(REPORTED), n))
        self.error_rad, self.q_ref_rad, self.tau_nm, self.q_rad = self.reported  # e = q_ref - q; tau: applied
        self.dq_rad_s = np.zeros(n)
        self.dq_ref_rad_s = np.zeros(n)
        self.tau_ff_nm = np.zeros(n)
        self._jump = np.zeros(n)
        self._absbuf = np.zeros(n)

        self.mode = IDLE
        self.reason_code = "waiting_for_state"
        self.reason = "waiting for the first robot state"
        self.fault_kind = ""  # "stale" | "state" while in FAULT
        self.trajectory_id = ""
        self.progress = 0.0
        self.have_state = False
        self.t_s = 0.0
        self._t_prev: float | None = None
        self._pending: PreparedTrajectory | None = None
        self._hold_request: str | None = None
        self._non_finite = False

        self.events: collections.deque = collections.deque(maxlen=256)
        self.ticks = 0
        self.stale_faults = 0  # watchdog trips
        self.saturated_ticks = np.zeros(n, dtype=np.int64)  # ticks in which each joint's effort was clipped
        # the steady tick in C (fasttick.py), sharing every array above; None: numpy only
        self.kernel: TickKernel | None = None
        self.kernel_unavailable: str | None = "not asked for (native=False)"
        if native:
            try:
                self.kernel = TickKernel(self)
                self.kernel_unavailable = None
            except NativeUnavailable as e:
                self.kernel_unavailable = str(e)
        self.native_ticks = 0  # ticks the kernel ran

    # -- inputs ------------------------------------------------------------------------------

    def observe(self, q_rad: np.ndarray, dq_rad_s: np.ndarray) -> None:
        """A new measured state (already decoded and validated by the wire contract)."""
        np.copyto(self.q_rad, q_rad)
        np.copyto(self.dq_rad_s, dq_rad_s)
        self.have_state = True

    def offer(self, trajectory: PreparedTrajectory) -> None:
        """A trajectory that passed `safety.check_trajectory`; decided on at the next tick (latest wins)."""
        self._pending = trajectory

    def request_hold(self, reason: str = "hold requested") -> None:
        """Stop where the arm is at the next tick (HOLD at the measured pose)."""
        self._hold_request = reason

    # -- the tick ----------------------------------------------------------------------------

    def tick(self, t_s: float, state_age_s: float) -> bool:
        """Advance to control time `t_s`; `state_age_s` = wall-clock age of the newest state.

        Returns True when `tau_nm` holds an effort to publish (False only before the
        first state, when there is no pose to hold).
        """
        cfg = self.config
        dt = cfg.period_s if self._t_prev is None else min(max(t_s - self._t_prev, 0.0), 4.0 * cfg.period_s)
        self._t_prev = t_s
        self.t_s = t_s
        self.ticks += 1
        kernel = self.kernel
        if (kernel is not None and self.mode != FAULT and self._pending is None and self._hold_request is None
                and state_age_s < cfg.stale_timeout_s and self.have_state and self.reason_code != "waiting_for_state"):
            # nothing but time moved on: steps 2-4 below in C, unless it finds a transition (it then
            # changes nothing, and the general tick runs)
            tracking = self.mode == TRACKING
            if kernel.reference(t_s, tracking) == KERNEL_OK:
                if tracking:
                    self.progress = kernel.progress
                kernel.dynamics()
                self.native_ticks += 1
                if kernel.effort(dt):
                    self._non_finite = False
                    return True
                return self._checked_output()
        if not self.have_state:
            if self._pending is not None:
                self._refuse(self._pending, "refused_no_state", "no robot state received yet", {})
                self._pending = None
            return False
        if self.reason_code == "waiting_for_state":  # first state: IDLE holds the pose found
            self._enter_hold(IDLE, "holding_start_pose", "holding the pose found at start-up", _AT_ACTUAL, {},
                             reset=True)

        # 1. stale state: safe hold, nothing else
        if state_age_s >= cfg.stale_timeout_s:
            if not (self.mode == FAULT and self.fault_kind == "stale"):
                self.stale_faults += 1
                self._enter_hold(FAULT, "stale_state", (
                    f"no robot state for {state_age_s * 1e3:.1f} ms (timeout {cfg.stale_timeout_s * 1e3:.1f} ms): "
                    "safe hold, gravity feed-forward at the last known pose"),
                    _SAFE, {"age_s": float(state_age_s), "timeout_s": cfg.stale_timeout_s})
            if self._pending is not None:
                self._refuse(self._pending, "refused_in_fault", f"controller in FAULT: {self.reason}", {})
                self._pending = None
            self.dynamics.update(self.q_rad)
            np.copyto(self.tau_ff_nm, self.dynamics.gravity_nm)
            np.clip(self.tau_ff_nm, -self.pid.gains.effort_limit_nm, self.pid.gains.effort_limit_nm, out=self.tau_nm)
            return self._checked_output()
        if self.mode == FAULT and self.fault_kind == "stale":
            self._enter_hold(HOLD, "state_restored", "robot state is back: holding the current pose",
                             _AT_ACTUAL, {}, reset=True)

        # 2. the reference at t (may start the next segment from the measured angles)
        arrived = self.follower.sample(t_s, self.q_rad, self.q_ref_rad, self.dq_ref_rad_s)
        if self.follower.rebased:
            self.pid.rebase(self.follower.jump)
        if self.mode == TRACKING:
            self.progress = self.follower.progress(t_s)
            if arrived:
                self._enter_hold(HOLD, "trajectory_done", f"holding at the end of {self.trajectory_id!r}",
                                 _AT_END, {"trajectory_id": self.trajectory_id})

        # 3. what changes the reference now: an implausible state, a new trajectory, a hold request
        violation = self.state_check.check(self.q_rad, self.dq_rad_s)
        if violation is not None:
            if not (self.mode == FAULT and self.fault_kind == "state"):
                self._enter_hold(FAULT, violation.code, f"measured state out of bounds: {violation.message()}: "
                                 "holding where it is", _AT_ACTUAL, violation.details())
        elif self.mode == FAULT and self.fault_kind == "state":
            self._enter_hold(HOLD, "state_plausible", "measured state back within bounds: holding the current pose",
                             _AT_ACTUAL, {})
        if self._pending is not None:
            traj, self._pending = self._pending, None
            self._decide(traj, t_s)
        if self._hold_request is not None:
            reason, self._hold_request = self._hold_request, None
            if self.mode != FAULT:
                self._enter_hold(HOLD, "hold_requested", reason, _AT_ACTUAL, {})
        if self.mode == TRACKING and cfg.path_tolerance_rad > 0.0:
            np.subtract(self.q_ref_rad, self.q_rad, out=self._absbuf)
            np.abs(self._absbuf, out=self._absbuf)
            if float(self._absbuf.max()) > cfg.path_tolerance_rad:
                j = int(np.argmax(self._absbuf))
                name = self.limits.names[j]
                err = float(self._absbuf[j])
                self._enter_hold(HOLD, "path_tolerance", (
                    f"{name} is {err:.4g} rad from its reference (tolerance {cfg.path_tolerance_rad:g} rad): "
                    f"{self.trajectory_id!r} aborted, holding the current pose"), _AT_ACTUAL,
                    {"joint": name, "error_rad": err, "tolerance_rad": cfg.path_tolerance_rad,
                     "trajectory_id": self.trajectory_id})

        # 4. the effort
        np.subtract(self.q_ref_rad, self.q_rad, out=self.error_rad)
        dyn = self.dynamics
        dyn.update(self.q_rad)
        np.copyto(self.tau_ff_nm, dyn.gravity_nm)
        self.pid.update(self.error_rad, self.dq_ref_rad_s, self.dq_rad_s, dyn.gravity_nm, dyn.inertia, dt,
                        self.tau_nm)
        self.saturated_ticks += self.pid.saturated
        return self._checked_output()

    # -- transitions (rare: these may build strings) -------------------------------------------

    def _decide(self, traj: PreparedTrajectory, t_s: float) -> None:
        if self.mode == FAULT:
            self._refuse(traj, "refused_in_fault", f"controller in FAULT: {self.reason}", {})
            return
        violation = check_start(traj, self.q_rad, self.limits)
        if violation is not None:
            self._refuse_violation(traj, violation)
            return
        # bumpless: the reference jumps from where it is now to the measured angles
        np.subtract(self.q_rad, self.q_ref_rad, out=self._jump)
        self.pid.rebase(self._jump)
        self.follower.start(traj, t_s, self.q_rad)
        self.follower.sample(t_s, self.q_rad, self.q_ref_rad, self.dq_ref_rad_s)
        previous = self.trajectory_id if self.mode == TRACKING else ""
        self.trajectory_id = traj.trajectory_id
        self.progress = 0.0
        what = f", replacing {previous!r} from the current pose" if previous else ""
        self._set_mode(TRACKING, "tracking", (
            f"tracking {traj.trajectory_id!r}: {traj.n_waypoints} waypoints in {traj.duration_s:.3f} s{what}"),
            INFO, {"trajectory_id": traj.trajectory_id, "waypoints": traj.n_waypoints,
                   "duration_s": traj.duration_s, "replaced": previous, "t0_s": t_s})

    def _enter_hold(self, mode: str, code: str, reason: str, where: str, details: dict,
                    reset: bool = False) -> None:
        """The one way into holding: IDLE's start pose, HOLD, FAULT (where = end / actual / safe)."""
        if where == _SAFE:
            self.pid.reset()  # the safe hold has no feedback at all
            self.follower.hold(self.q_rad)
            np.copyto(self.q_ref_rad, self.q_rad)
        elif where == _AT_END:
            traj = self.follower.trajectory
            if traj is not None:
                self.follower.hold(traj.q_rad[-1])  # the reference arrived there: continuous, no jump
            self.follower.sample(self.t_s, self.q_rad, self.q_ref_rad, self.dq_ref_rad_s)
            self.progress = 1.0
        else:  # _AT_ACTUAL: hold the measured pose, bumplessly
            if reset:
                self.pid.reset()
            else:
                np.subtract(self.q_rad, self.q_ref_rad, out=self._jump)
                self.pid.rebase(self._jump)
            self.follower.hold(self.q_rad)
            np.copyto(self.q_ref_rad, self.q_rad)
            self.dq_ref_rad_s.fill(0.0)
        self.fault_kind = ("stale" if where == _SAFE else "state") if mode == FAULT else ""
        self._set_mode(mode, code, reason, ERROR if mode == FAULT else INFO, details)

    def _set_mode(self, mode: str, code: str, reason: str, level: str, details: dict) -> None:
        previous = self.mode
        self.mode, self.reason_code, self.reason = mode, code, reason
        change = f"{previous} -> {mode}" if previous != mode else mode
        self.events.append((level, code, f"{change}: {reason}",
                            {"mode": mode, "previous_mode": previous, **details}))

    def _refuse(self, traj: PreparedTrajectory, code: str, why: str, details: dict) -> None:
        self.events.append((WARNING, code, f"trajectory {traj.trajectory_id!r} refused: {why}; "
                            f"{self.mode} unchanged", {"trajectory_id": traj.trajectory_id, "mode": self.mode,
                                                        **details}))

    def _refuse_violation(self, traj: PreparedTrajectory, v: Violation) -> None:
        self._refuse(traj, f"refused_{v.code}", v.message(), v.details())

    def _checked_output(self) -> bool:
        # belt and braces: a non-finite effort is never published (the robot's own watchdog then brakes)
        if math.isfinite(float(self.tau_nm.sum())):
            self._non_finite = False
            return True
        if not self._non_finite:
            self._non_finite = True
            self.events.append((ERROR, "non_finite_effort", "computed a non-finite effort: not published",
                                {"mode": self.mode}))
        return False
