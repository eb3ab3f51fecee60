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

The per-tick step is C (`_tick.c`, through kernel.py); this module holds the
trajectory and the transitions. Never imports zenoh.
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


class WaypointFollower:
    """The reference of one trajectory, or of a fixed hold pose, tick by tick.

    Its state (segment start, goal and slope, the waypoint headed for, the times) lives in the
    controller's kernel (kernel.py), and so does its per-tick step: `sample(t_s)` is `_tick.c`'s, which
    reads the measured angles `kernel.q` and writes `kernel.q_ref` / `kernel.dq_ref` and `kernel.progress`;
    it returns True once the last waypoint's time has passed. Crossing waypoint i-1's time starts the
    segment to waypoint i from the measured angles; `rebased` and `jump` then say so (`jump` = new
    reference minus the old one at this instant) and the PID's hand-over has absorbed the jump.
    Here: the transitions (`hold`, `start`).
    """

    def __init__(self, kernel) -> None:
        self._k = kernel
        self.trajectory: PreparedTrajectory | None = None
        self.jump = kernel.jump  # how far the reference jumped at the last re-basing (rad)
        self.sample = kernel.sample
        kernel.bind(q_rad=None, time_to_goal_s=None)
        kernel.arrived[0] = True

    t0_s = property(lambda self: float(self._k.t0[0]), doc="control time at which the trajectory started")
    index = property(lambda self: int(self._k.index[0]), doc="the waypoint being headed for")
    arrived = property(lambda self: bool(self._k.arrived[0]), doc="past the last waypoint's time (or holding)")
    rebased = property(lambda self: bool(self._k.rebased[0]),
                       doc="the last sample() started a new segment from the measured angles")
    progress = property(lambda self: float(self._k.progress[0]),
                        doc="fraction of the trajectory's time elapsed at the last sample(), 0..1 (1 while holding "
                        "after it)")

    def hold(self, q_rad: np.ndarray) -> None:
        """Reference = `q_rad`, still, until the next `start`."""
        k = self._k
        self.trajectory = None
        k.bind(q_rad=None, time_to_goal_s=None)
        k.arrived[0], k.rebased[0] = True, False
        np.copyto(k.q_goal, q_rad)
        k.slope.fill(0.0)

    def start(self, trajectory: PreparedTrajectory, t_s: float) -> None:
        """Begin `trajectory` at control time `t_s` from the measured angles (`kernel.q`)."""
        self._k.bind(q_rad=trajectory.q_rad, time_to_goal_s=trajectory.time_to_goal_s)
        self.trajectory = trajectory
        self._k.start(t_s)
