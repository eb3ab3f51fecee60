"""Limit checks of trajectories and of the measured state, with errors that name what failed.

- `check_trajectory(traj, limits)`: every waypoint inside the joint position
  limits (continuous joints have none), and every joint's speed between
  consecutive waypoints within its velocity limit. Runs off the realtime thread
  (it is O(N)), when a trajectory arrives.
- `check_start(traj, q, limits)`: the speed from the current measured angles to
  the first waypoint. Runs in the tick that picks the trajectory up (7 values).
- `StateCheck.check()`: the measured state is plausible (angles within the
  limits plus a tolerance, speeds below a fault threshold). Runs every tick, in
  C (`_tick.c`); this side names what failed.

A failed check returns a `Violation` naming the waypoint, the joint, the
quantity, the value and the limit (Ruckig's habit), never raises in the loop,
and never imports zenoh.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from curvvae.robot.gen3 import JointLimits

from .interpolation import PreparedTrajectory

__all__ = ["Violation", "check_trajectory", "check_start", "StateCheck", "SPEED_RTOL"]

# a trajectory planned exactly at the limit must not be refused for float rounding
SPEED_RTOL = 1e-6


@dataclasses.dataclass(frozen=True)
class Violation:
    """One limit violation. `waypoint` is None for a measured-state violation."""

    code: str  # position_limit | velocity_limit | start_velocity | state_position | state_velocity
    joint: str
    quantity: str  # "position" | "speed"
    value: float
    limit: float
    unit: str  # "rad" | "rad/s"
    waypoint: int | None = None
    bound: str = ""  # "lower" | "upper" for positions

    def message(self) -> str:
        where = f"waypoint {self.waypoint} " if self.waypoint is not None else ""
        if self.code == "start_velocity":
            where = "waypoint 0 (from the current position) "
        elif self.code == "velocity_limit":
            where = f"waypoint {self.waypoint} (from waypoint {self.waypoint - 1}) "
        if self.quantity == "position":
            rel = "below the lower" if self.bound == "lower" else "above the upper"
            return (f"{where}{self.joint} position {self.value:.6g} {self.unit} is {rel} limit "
                    f"{self.limit:.6g} {self.unit}")
        return f"{where}{self.joint} speed {self.value:.6g} {self.unit} exceeds the limit {self.limit:.6g} {self.unit}"

    def details(self) -> dict:
        out = {"code": self.code, "joint": self.joint, "quantity": self.quantity, "value": float(self.value),
               "limit": float(self.limit), "unit": self.unit}
        if self.waypoint is not None:
            out["waypoint"] = int(self.waypoint)
        if self.bound:
            out["bound"] = self.bound
        return out


def _first(bad: np.ndarray) -> tuple[int, int]:
    """(waypoint, joint) of the first violation in waypoint order."""
    i, j = np.argwhere(bad)[0]
    return int(i), int(j)


def check_trajectory(traj: PreparedTrajectory, limits: JointLimits) -> Violation | None:
    """Position limits at every waypoint, then speeds between consecutive waypoints."""
    lim = limits.arrays()
    q = traj.q_rad  # (N, 7)
    lo, hi = lim["position_lo_rad"], lim["position_hi_rad"]  # ±inf for continuous joints
    below, above = q < lo, q > hi
    if below.any() or above.any():
        bad = below | above
        i, j = _first(bad)
        low = bool(below[i, j])
        return Violation("position_limit", limits.names[j], "position", float(q[i, j]),
                         float(lo[j] if low else hi[j]), "rad", waypoint=i, bound="lower" if low else "upper")
    if q.shape[0] > 1:
        speed = np.abs(np.diff(q, axis=0)) / np.diff(traj.time_to_goal_s)[:, None]  # (N-1, 7)
        vmax = lim["velocity_rad_s"] * (1.0 + SPEED_RTOL)
        bad = speed > vmax
        if bad.any():
            i, j = _first(bad)
            return Violation("velocity_limit", limits.names[j], "speed", float(speed[i, j]),
                             float(lim["velocity_rad_s"][j]), "rad/s", waypoint=i + 1)
    return None


def check_start(traj: PreparedTrajectory, q_rad: np.ndarray, limits: JointLimits) -> Violation | None:
    """The speed from the measured angles `q_rad` to waypoint 0, reached at time_to_goal_s[0]."""
    t0 = float(traj.time_to_goal_s[0])
    for j in range(q_rad.shape[0]):
        speed = abs(float(traj.q_rad[0, j]) - float(q_rad[j])) / t0
        vmax = limits.velocity_rad_s[j]
        if speed > vmax * (1.0 + SPEED_RTOL):
            return Violation("start_velocity", limits.names[j], "speed", speed, vmax, "rad/s", waypoint=0)
    return None


class StateCheck:
    """Is the measured state plausible? Angles within the limits ± `position_tolerance_rad`, speeds
    below `velocity_fault_rad_s`. The bounds live in the controller's kernel (kernel.py) and the check
    is `_tick.c`'s (on `kernel.q` and `kernel.dq`, every tick); here: the Violation that names what failed."""

    def __init__(self, limits: JointLimits, position_tolerance_rad: float, velocity_fault_rad_s: float,
                 kernel) -> None:
        lim = limits.arrays()
        self.limits = limits
        self._k = kernel
        self.lo, self.hi = kernel.lo, kernel.hi
        np.subtract(lim["position_lo_rad"], position_tolerance_rad, out=self.lo)
        np.add(lim["position_hi_rad"], position_tolerance_rad, out=self.hi)
        self.velocity_fault_rad_s = float(velocity_fault_rad_s)
        kernel.vfault[0] = self.velocity_fault_rad_s
        self._check = kernel.check_state

    def check(self) -> Violation | None:
        """The measured state (kernel.q, kernel.dq): None, or what is implausible."""
        j = self._check()
        if j < 0:
            return None
        k, n = self._k, len(self.limits.names)
        if j < n:
            q = float(k.q[j])
            low = bool(q < self.lo[j])  # (a NaN angle is out of bounds too, named against the upper limit)
            return Violation("state_position", self.limits.names[j], "position", q,
                             float(self.lo[j] if low else self.hi[j]), "rad", bound="lower" if low else "upper")
        j -= n
        return Violation("state_velocity", self.limits.names[j], "speed", float(k.dq[j]), self.velocity_fault_rad_s,
                         "rad/s")
