"""The paper's reference: each joint moves linearly from its *actual* angle to the next waypoint.

Section V: "The realtime control computer computes intermediate waypoint joint
positions to move each joint linearly from its current actual angle to arrive
at the next desired angle at the desired time." So a segment is not the line
between two waypoints: when the controller starts heading for waypoint i (at the
trajectory's start, or on the first tick at or after waypoint i-1's time), it
takes the joints' measured angles at that tick as the segment's start and
arrives at q_i at time-to-goal T_i:

    q_ref(t) = q_start + (q_i - q_start) * (t - t_start) / (T_i - t_start)

`time_to_goal_s` is cumulative from the trajectory's start (strictly
increasing, > 0; see `JointTrajectory`). After the last waypoint's time the
reference stays at the last waypoint.

Every re-basing onto the measured angles makes the reference jump by the
tracking error at that instant; the follower reports that jump (`jump`,
`rebased`) so the PID can absorb it bumplessly.

Never allocates in `sample` (all buffers are preallocated), never raises in
the loop, never imports zenoh.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from curvvae.robot.gen3 import N_JOINTS

__all__ = ["PreparedTrajectory", "WaypointFollower"]


@dataclasses.dataclass(frozen=True, eq=False)
class PreparedTrajectory:
    """A joint trajectory ready for the loop: contiguous read-only float64 arrays.

    `q_rad` (N, 7) waypoints; `time_to_goal_s` (N,) cumulative from the start,
    strictly increasing and > 0 (the wire contract guarantees it; checked again
    here because a PreparedTrajectory can also be built in-process).
    """

    trajectory_id: str
    q_rad: np.ndarray  # (N, 7)
    time_to_goal_s: np.ndarray  # (N,)

    def __post_init__(self) -> None:
        q = np.ascontiguousarray(self.q_rad, dtype=np.float64)
        t = np.ascontiguousarray(self.time_to_goal_s, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != N_JOINTS or q.shape[0] < 1:
            raise ValueError(f"q_rad: expected shape (N, {N_JOINTS}) with N >= 1, got {q.shape}")
        if t.shape != (q.shape[0],):
            raise ValueError(f"time_to_goal_s: expected shape ({q.shape[0]},), got {t.shape}")
        if not (np.isfinite(q).all() and np.isfinite(t).all()):
            raise ValueError("q_rad and time_to_goal_s must be finite")
        if t[0] <= 0.0 or (np.diff(t) <= 0.0).any():
            raise ValueError("time_to_goal_s must be > 0 and strictly increasing")
        q = q.copy() if q is self.q_rad and q.flags.writeable else q
        t = t.copy() if t is self.time_to_goal_s and t.flags.writeable else t
        q.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "q_rad", q)
        object.__setattr__(self, "time_to_goal_s", t)

    @property
    def n_waypoints(self) -> int:
        return self.q_rad.shape[0]

    @property
    def duration_s(self) -> float:
        return float(self.time_to_goal_s[-1])


# WaypointFollower's scalars live in one float64 array so the C tick (_tick.c) reads and advances
# the same state: (control time the trajectory started, segment start time, segment goal time,
# waypoint index headed for, arrived, rebased)
_T0, _T_START, _T_GOAL, _INDEX, _ARRIVED, _REBASED = range(6)


def _scalar(slot: int, kind: type = float, doc: str = "") -> property:
    def get(self):
        return kind(self._s[slot])

    def set(self, value) -> None:
        self._s[slot] = value

    return property(get, set, doc=doc)


class WaypointFollower:
    """Samples the reference of one trajectory, or of a fixed hold pose, tick by tick."""

    t0_s = _scalar(_T0, doc="control time at which the trajectory started")
    index = _scalar(_INDEX, int, "the waypoint being headed for")
    arrived = _scalar(_ARRIVED, bool, "past the last waypoint's time (or holding)")
    rebased = _scalar(_REBASED, bool, "the last sample() started a new segment from the measured angles")
    _t_start = _scalar(_T_START)
    _t_goal = _scalar(_T_GOAL)

    def __init__(self, n_joints: int = N_JOINTS) -> None:
        self._s = np.zeros(6)
        self.trajectory: PreparedTrajectory | None = None
        self.arrived = True
        self.jump = np.zeros(n_joints)  # how far the reference jumped at that re-basing (rad)
        self._q_start = np.zeros(n_joints)  # segment start: measured angles
        self._q_goal = np.zeros(n_joints)  # copy of the waypoint headed for (or the hold pose)
        self._slope = np.zeros(n_joints)  # rad/s along the segment
        self._tmp = np.zeros(n_joints)

    # -- what the state machine calls on transitions ----------------------------------------

    def hold(self, q_rad: np.ndarray) -> None:
        """Reference = `q_rad`, still, until the next `start`."""
        self.trajectory = None
        self.arrived = True
        self.rebased = False
        np.copyto(self._q_goal, q_rad)
        self._slope.fill(0.0)

    def start(self, trajectory: PreparedTrajectory, t_s: float, q_actual: np.ndarray) -> None:
        """Begin `trajectory` at control time `t_s` from the measured angles `q_actual`."""
        self.trajectory = trajectory
        self.t0_s = t_s
        self.arrived = False
        self.index = 0
        self._begin_segment(0, t_s, q_actual)

    # -- the tick ------------------------------------------------------------------------------

    def sample(self, t_s: float, q_actual: np.ndarray, q_ref_out: np.ndarray, dq_ref_out: np.ndarray) -> bool:
        """Write the reference at `t_s` into the outputs; True once the last waypoint's time has passed.

        Crossing waypoint i-1's time starts the segment to waypoint i from
        `q_actual`; `rebased` and `jump` then say so (`jump` = new reference minus
        the old one at this instant).
        """
        self.rebased = False
        traj = self.trajectory
        if traj is not None and not self.arrived and t_s >= self._t_goal:
            times = traj.time_to_goal_s
            n = times.shape[0]
            i = self.index + 1
            rel = t_s - self.t0_s
            while i < n and times[i] <= rel:  # skip waypoints whose time already passed (dense or late)
                i += 1
            if i >= n:
                self.index = n - 1
                self.arrived = True
                np.copyto(self._q_goal, traj.q_rad[n - 1])
                self._slope.fill(0.0)
            else:
                # the reference at this instant was the old goal (its time has passed): jump = q_actual - old goal
                np.subtract(q_actual, self._q_goal, out=self.jump)
                self.index = i
                self._begin_segment(i, t_s, q_actual)
                self.rebased = True
        if self.arrived or traj is None:
            np.copyto(q_ref_out, self._q_goal)
            dq_ref_out.fill(0.0)
            return self.arrived
        # q_ref = q_start + slope * (t - t_start)
        np.multiply(self._slope, t_s - self._t_start, out=self._tmp)
        np.add(self._q_start, self._tmp, out=q_ref_out)
        np.copyto(dq_ref_out, self._slope)
        return False

    def progress(self, t_s: float) -> float:
        """Fraction of the trajectory's time elapsed, 0..1 (1 while holding after it)."""
        traj = self.trajectory
        if traj is None:
            return 1.0 if self.arrived else 0.0
        return min(1.0, max(0.0, (t_s - self.t0_s) / traj.duration_s))

    def _begin_segment(self, i: int, t_s: float, q_actual: np.ndarray) -> None:
        traj = self.trajectory
        assert traj is not None
        np.copyto(self._q_start, q_actual)
        np.copyto(self._q_goal, traj.q_rad[i])
        self._t_start = t_s
        self._t_goal = self.t0_s + float(traj.time_to_goal_s[i])
        span = self._t_goal - t_s
        if span > 1e-9:
            np.subtract(self._q_goal, self._q_start, out=self._slope)
            np.divide(self._slope, span, out=self._slope)
        else:  # a goal at this very instant: the reference is the goal itself
            np.copyto(self._q_start, self._q_goal)
            self._slope.fill(0.0)
