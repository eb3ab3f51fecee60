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

Every tick's arithmetic — the reference along the segment, the state check,
the path tolerance, the PID effort with M(q) and g(q) — is C (`_tick.c`,
through kernel.py), on one block of C memory that every array here is a view
of; this module decides the transitions between those steps.

`tick` never allocates arrays, logs or blocks: events are appended, as
`(level, code, message, details)`, to `events` (a bounded deque) for a non-
realtime thread to publish. Strings are only built on the rare transitions.
Never imports zenoh.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

from curvvae.robot.gen3 import GEN3_LIMITS, JointLimits
from curvvae_proto.messages import CONTROLLER_MODES

from .interpolation import PreparedTrajectory, WaypointFollower
from .kernel import NJ, Kernel
from .pid import JointPid, PidGains
from .safety import StateCheck, Violation, check_start

if TYPE_CHECKING:  # only its type: the state machine is given the arm's dynamics, built by main
    from .dynamics import ArmDynamics

__all__ = ["ControllerConfig", "Controller", "IDLE", "TRACKING", "HOLD", "FAULT", "MODES"]

IDLE, TRACKING, HOLD, FAULT = CONTROLLER_MODES
MODES = CONTROLLER_MODES

# Controller.reported's rows, in order
REPORTED = ("error_rad", "q_ref_rad", "tau_nm", "q_rad")

# where _enter_hold puts the reference
_AT_END, _AT_ACTUAL, _SAFE = "end", "actual", "safe"

INFO, WARNING, ERROR = "info", "warning", "error"  # EventLog levels: accept, reject, fault


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """What the state machine needs; built from the service settings (main.controller_config) or directly in
    tests. Its defaults are the service's: every setting that sets one of these fields takes its default from
    here (config.py), as every service's settings take theirs from its core."""

    gains: PidGains
    limits: JointLimits = GEN3_LIMITS
    period_s: float = 0.002  # 500 Hz
    stale_timeout_s: float = 0.010  # no new state for this long (wall-clock) -> FAULT
    path_tolerance_rad: float = 0.2  # |reference - measured| beyond -> HOLD; 0 = off
    state_position_tolerance_rad: float = 0.05  # measured angles this far beyond a limit -> FAULT
    # measured speed above -> FAULT: 2 x the 0.8727 rad/s (50 deg/s) that every accepted trajectory keeps to
    # (the URDF's limit, checked at intake), which is also the Gen3 user guide's hardware maximum of joints
    # 1-4 (100 deg/s): a measured speed above it is either a bad measurement or a motion no accepted
    # trajectory asks for (a controller going unstable), so the state is implausible. The wrist's hardware
    # maximum (180 deg/s) is higher, but no plan moves it faster than 50 deg/s either; one threshold keeps
    # the check simple and strict.
    state_velocity_fault_rad_s: float = 2.0 * GEN3_LIMITS.velocity_rad_s[0]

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

    def __init__(self, config: ControllerConfig, dynamics: ArmDynamics, kernel: Kernel | None = None) -> None:
        """`kernel`: the state block and its per-tick arithmetic (default: a new `kernel.Kernel`, the C one;
        the tests also run the numpy oracle's)."""
        self.config = config
        self.limits = config.limits
        self.dynamics = dynamics  # g(q) and M(q) from Pinocchio, for this thread only
        if len(config.limits.names) != NJ:
            raise ValueError(f"the controller's tick is for {NJ} joints, the limits name {len(config.limits.names)}")
        # every array of the tick lives in the kernel's one block of C memory; these are views of it
        self.kernel = k = kernel if kernel is not None else Kernel()
        self.pid = JointPid(config.gains, k)
        self.follower = WaypointFollower(k)
        self.state_check = StateCheck(config.limits, config.state_position_tolerance_rad,
                                      config.state_velocity_fault_rad_s, k)
        k.path_tol[0] = config.path_tolerance_rad
        # measured, reference, error and command, read by the loop after each tick. The four the status
        # reports are rows of one block (`reported`), copied in one go (loop.StatusBoard).
        self.reported = k.reported
        self.error_rad, self.q_ref_rad, self.tau_nm, self.q_rad = self.reported  # e = q_ref - q; tau: applied
        self.dq_rad_s = k.dq
        self.dq_ref_rad_s = k.dq_ref
        self.tau_ff_nm = k.tau_ff
        self.saturated_ticks = k.sat_ticks  # ticks in which each joint's effort was clipped
        self._jump = np.zeros(NJ)
        # Pinocchio's configuration vector, written by the kernel (its layout from the arm's model)
        layout = dynamics.kinematics.configuration_layout()
        nq = dynamics.kinematics.model.nq
        if nq > len(k.qp):
            raise ValueError(f"the arm's configuration has {nq} entries, the kernel room for {len(k.qp)}")
        k.n_cont[0], k.n_rev[0] = len(layout["cont_j"]), len(layout["rev_j"])
        for name, idx in layout.items():
            getattr(k, name)[:len(idx)] = idx
        self._qp = k.qp[:nq]
        self._g, self._M = dynamics.gravity_nm, dynamics.inertia  # views into Pinocchio's data, fixed addresses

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
        if not self.have_state:
            if self._pending is not None:
                self._refuse(self._pending, "refused_no_state", "no robot state received yet", {})
                self._pending = None
            return False
        if self.reason_code == "waiting_for_state":  # first state: IDLE holds the pose found
            self._enter_hold(IDLE, "holding_start_pose", "holding the pose found at start-up", _AT_ACTUAL, {},
                             reset=True)
        k = self.kernel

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
            k.configure()
            self.dynamics.compute(self._qp)
            np.copyto(self.tau_ff_nm, self._g)
            np.clip(self.tau_ff_nm, -self.pid.gains.effort_limit_nm, self.pid.gains.effort_limit_nm, out=self.tau_nm)
            return self._checked_output(math.isfinite(float(self.tau_nm.sum())))
        if self.mode == FAULT and self.fault_kind == "stale":
            self._enter_hold(HOLD, "state_restored", "robot state is back: holding the current pose",
                             _AT_ACTUAL, {}, reset=True)

        # 2. the reference at t (may start the next segment from the measured angles)
        arrived = k.sample(t_s)
        if self.mode == TRACKING:
            self.progress = float(k.progress[0])
            if arrived:
                self._enter_hold(HOLD, "trajectory_done", f"holding at the end of {self.trajectory_id!r}",
                                 _AT_END, {"trajectory_id": self.trajectory_id})

        # 3. what changes the reference now: an implausible state, a new trajectory, a hold request
        violation = self.state_check.check()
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
            j = k.path_check()
            if j >= 0:
                name = self.limits.names[j]
                err = abs(float(self.q_ref_rad[j]) - float(self.q_rad[j]))
                self._enter_hold(HOLD, "path_tolerance", (
                    f"{name} is {err:.4g} rad from its reference (tolerance {cfg.path_tolerance_rad:g} rad): "
                    f"{self.trajectory_id!r} aborted, holding the current pose"), _AT_ACTUAL,
                    {"joint": name, "error_rad": err, "tolerance_rad": cfg.path_tolerance_rad,
                     "trajectory_id": self.trajectory_id})

        # 4. the effort: e = q_ref - q, the PID scaled by M(q) plus g(q), clipped
        k.configure()
        self.dynamics.compute(self._qp)
        return self._checked_output(k.effort(dt_s=dt, g=self._g, M=self._M))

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
        self.follower.start(traj, t_s)
        self.follower.sample(t_s)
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
            self.follower.sample(self.t_s)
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

    def _checked_output(self, finite: bool) -> bool:
        # belt and braces: a non-finite effort is never published (the robot's own watchdog then brakes)
        if finite:
            self._non_finite = False
            return True
        if not self._non_finite:
            self._non_finite = True
            self.events.append((ERROR, "non_finite_effort", "computed a non-finite effort: not published",
                                {"mode": self.mode}))
        return False
