"""Time-to-goal per joint waypoint: velocity scaling, then Ruckig, segment by segment.

Two passes, as in the paper ("joint changes are scaled so the robot never
moves unreasonably quickly") with Ruckig's jerk-limited profiles on top:

1. Scaling: each segment gets at least its nominal spacing (0.1 s for 64
   waypoints in 6.4 s) and more if a joint would exceed `speed_fraction` of its
   velocity limit: dt_i = max(nominal_i, max_j |Δq_ij| / (f · v_max_j)).
2. Ruckig, state to state: segment i runs from waypoint i-1 (position,
   velocity, acceleration where the previous segment ended) to waypoint i with a
   target velocity from the neighbouring segments (zero where a joint turns
   round, and at the end) and `minimum_duration = dt_i`, under the velocity,
   acceleration and jerk limits. Its duration is the segment's time-to-goal, so
   a segment is never shorter than its nominal spacing. Intermediate-waypoint
   planning (Ruckig Pro's cloud service) is never used: segments are chained here.

Failures come back as `TimingError` naming the segment and Ruckig's result.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory


class TimingError(ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class TimingConfig:
    speed_fraction: float = 0.9  # of each joint's velocity limit, for the scaling pass
    jerk_rad_s3: float = 50.0  # Ruckig's jerk limit (every joint)


@dataclasses.dataclass
class Timing:
    time_to_goal_s: np.ndarray  # (n,) cumulative from the start, strictly increasing
    segment_s: np.ndarray  # (n,) duration of each segment (from the previous waypoint or the start)
    scaled: np.ndarray  # (n,) bool: the velocity limit stretched this segment beyond nominal
    ruckig_s: float  # time spent in Ruckig


def time_path(q_start: np.ndarray, q: np.ndarray, nominal_s: np.ndarray, v_max: np.ndarray, a_max: np.ndarray,
              config: TimingConfig = TimingConfig()) -> Timing:
    """Timing for joint waypoints q (n, 7) starting from q_start (7,); nominal_s (n,) minimum segment durations."""
    n, dof = q.shape
    prev = np.vstack([q_start[None, :], q[:-1]])
    dq = q - prev
    dt = np.maximum(nominal_s, (np.abs(dq) / (config.speed_fraction * v_max)).max(axis=1))
    scaled = dt > nominal_s + 1e-12
    # target velocities at each waypoint: mean of the adjacent segments' speeds, zero where a joint reverses
    v_seg = dq / dt[:, None]
    v_target = np.zeros_like(q)
    if n > 1:
        a, b = v_seg[:-1], v_seg[1:]
        v_target[:-1] = np.where(a * b > 0, (a * dt[:-1, None] + b * dt[1:, None]) / (dt[:-1, None] + dt[1:, None]),
                                 0.0)
    v_target = np.clip(v_target, -config.speed_fraction * v_max, config.speed_fraction * v_max)

    t0 = time.perf_counter()
    otg, inp, traj = Ruckig(dof), InputParameter(dof), Trajectory(dof)
    inp.max_velocity, inp.max_acceleration = v_max.tolist(), a_max.tolist()
    inp.max_jerk = [config.jerk_rad_s3] * dof
    pos, vel, acc = q_start.tolist(), [0.0] * dof, [0.0] * dof
    seg = np.zeros(n)
    for i in range(n):
        inp.current_position, inp.current_velocity, inp.current_acceleration = pos, vel, acc
        inp.target_position, inp.target_velocity = q[i].tolist(), v_target[i].tolist()
        inp.target_acceleration = [0.0] * dof
        inp.minimum_duration = float(dt[i])
        result = otg.calculate(inp, traj)
        if result not in (Result.Working, Result.Finished):
            raise TimingError(f"segment {i} (to waypoint {i}): Ruckig failed with {result.name}")
        seg[i] = max(traj.duration, dt[i])
        pos, vel, acc = q[i].tolist(), v_target[i].tolist(), [0.0] * dof
    return Timing(np.cumsum(seg), seg, scaled, time.perf_counter() - t0)
