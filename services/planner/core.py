"""The planner's logic without Zenoh: learned fork-tip waypoints -> a checked, timed joint trajectory.

    poses (data frame) --place--> base frame --approach--> + path from the arm's pose
        --ik.solve_path--> joint waypoints --checks--> --timing.time_path--> Plan (+ report)

Every check that fails raises `PlanError` whose message names the waypoint,
the joint (where there is one), the value and the limit; nothing is sent to
the controller then. Never imports zenoh; never holds robot state of its own
(the caller passes the arm's current joint angles).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from curvvae.robot.gen3 import GEN3_LIMITS, JOINT_NAMES, JointLimits
from curvvae.robot.kinematics import Kinematics

from .ik import IKConfig, solve_path
from .placement import approach, place
from .timing import TimingConfig, TimingError, time_path


class PlanError(ValueError):
    """A plan the planner refuses: `code` is machine-readable, `details` names waypoint/joint/value/limit."""

    def __init__(self, code: str, message: str, **details: Any):
        super().__init__(message)
        self.code, self.message, self.details = code, message, details


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    food_xyz_m: tuple[float, float, float] = (0.5, 0.0, 0.02)  # where the data frame's origin goes in base
    food_yaw_rad: float = 0.0  # heading of the data frame about the base's z
    approach_height_m: float = 0.08  # come down onto the start from this far above it
    approach_step_m: float = 0.01  # approach waypoint spacing: travel ...
    approach_step_rad: float = math.radians(3.0)  # ... and rotation
    approach_speed_m_s: float = 0.1  # nominal approach speed (sets the approach waypoints' nominal spacing)
    max_position_error_m: float = 1e-3  # IK residual a waypoint may keep
    max_rotation_error_rad: float = math.radians(1.0)
    min_limit_margin_rad: float = 0.02  # every limited joint stays this far inside its range
    ik: IKConfig = IKConfig()
    timing: TimingConfig = TimingConfig()


@dataclasses.dataclass
class PlanReport:
    position_error_m: np.ndarray  # (N,) IK residual per waypoint
    rotation_error_rad: np.ndarray  # (N,)
    duration_s: float
    peak_joint_speed_rad_s: float
    peak_joint: str
    min_limit_margin_rad: float  # smallest distance of a limited joint to its limit (inf: none limited)
    min_margin_joint: str
    scaled_segments: int  # segments the velocity limit stretched beyond nominal
    n_approach: int  # waypoints before the learned trajectory's first
    ik_s: float
    ruckig_s: float
    planning_s: float

    def summary(self) -> dict[str, Any]:
        return {"duration_s": self.duration_s, "waypoints": int(len(self.position_error_m)),
                "n_approach": self.n_approach, "max_position_error_m": float(self.position_error_m.max()),
                "max_rotation_error_rad": float(self.rotation_error_rad.max()),
                "peak_joint_speed_rad_s": self.peak_joint_speed_rad_s, "peak_joint": self.peak_joint,
                "min_limit_margin_rad": self.min_limit_margin_rad, "min_margin_joint": self.min_margin_joint,
                "scaled_segments": self.scaled_segments, "planning_s": self.planning_s, "ik_s": self.ik_s,
                "ruckig_s": self.ruckig_s}


@dataclasses.dataclass
class Plan:
    q_rad: np.ndarray  # (N, 7) joint waypoints
    time_to_goal_s: np.ndarray  # (N,) cumulative from the start of execution
    tip_position_m: np.ndarray  # (N, 3) the fork-tip targets in the base frame
    tip_rotation: np.ndarray  # (N, 3, 3)
    report: PlanReport


class Planner:
    def __init__(self, kin: Kinematics, config: PlannerConfig = PlannerConfig()):
        self.kin, self.config = kin, config
        a = kin.limits.arrays()
        self._lo, self._hi = a["position_lo_rad"], a["position_hi_rad"]
        self._v_max, self._a_max = a["velocity_rad_s"], a["acceleration_rad_s2"]

    @property
    def limits(self) -> JointLimits:
        return self.kin.limits

    def plan(self, poses: np.ndarray, t_s: np.ndarray, q_now: np.ndarray) -> Plan:
        """poses (n, 7) fork-tip poses in the data frame at times t_s (n,); q_now (7,) the arm's angles now."""
        t_start = time.perf_counter()
        c = self.config
        q_now = np.asarray(q_now, dtype=np.float64)
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) < 2 or len(t_s) != len(poses):
            raise PlanError("bad_trajectory", f"expected (n >= 2, 7) poses with n times, got {poses.shape} "
                                              f"and {len(t_s)} times")
        self._check_inside(q_now[None, :], "the arm's current pose", 0.0)

        p_traj, R_traj = place(poses, c.food_xyz_m, c.food_yaw_rad)
        M_now = self.kin.tip_pose(q_now)
        p_app, R_app = approach(M_now.translation, M_now.rotation, p_traj[0], R_traj[0], height_m=c.approach_height_m,
                                step_m=c.approach_step_m, step_rad=c.approach_step_rad)
        positions, rotations = np.concatenate([p_app, p_traj]), np.concatenate([R_app, R_traj])
        m = len(p_app)
        step_s = c.approach_step_m / c.approach_speed_m_s
        nominal = np.concatenate([np.full(m + 1, step_s), np.diff(np.asarray(t_s, dtype=np.float64))])

        t_ik = time.perf_counter()
        ik = solve_path(self.kin, positions, rotations, q_now, c.ik)
        ik_s = time.perf_counter() - t_ik
        self._check_residuals(ik.position_error_m, ik.rotation_error_rad, m)
        margin, margin_joint = self._check_inside(ik.q_rad, "waypoint", c.min_limit_margin_rad, m)

        try:
            timing = time_path(q_now, ik.q_rad, nominal, self._v_max, self._a_max, c.timing)
        except TimingError as e:
            raise PlanError("timing_failed", str(e)) from None
        prev = np.vstack([q_now[None, :], ik.q_rad[:-1]])
        speed = np.abs(ik.q_rad - prev) / timing.segment_s[:, None]  # (N, 7) the controller's linear moves
        i, j = np.unravel_index(int(np.argmax(speed / self._v_max)), speed.shape)
        if speed[i, j] > self._v_max[j] * (1 + 1e-9):
            raise PlanError("joint_speed", f"{self._where(i, m)}, {JOINT_NAMES[j]}: {speed[i, j]:.4f} rad/s exceeds "
                                           f"its limit {self._v_max[j]:.4f} rad/s", waypoint=int(i),
                            joint=JOINT_NAMES[j], value=float(speed[i, j]), limit=float(self._v_max[j]))
        report = PlanReport(ik.position_error_m, ik.rotation_error_rad, float(timing.time_to_goal_s[-1]),
                            float(speed[i, j]), JOINT_NAMES[j], margin, margin_joint, int(timing.scaled.sum()), m,
                            ik_s, timing.ruckig_s, time.perf_counter() - t_start)
        return Plan(ik.q_rad, timing.time_to_goal_s, positions, rotations, report)

    # --- checks ------------------------------------------------------------------------------------

    @staticmethod
    def _where(i: int, m: int) -> str:
        return f"waypoint {i} (approach {i + 1} of {m})" if i < m else f"waypoint {i} (trajectory {i - m + 1})"

    def _check_residuals(self, ep: np.ndarray, er: np.ndarray, m: int) -> None:
        c = self.config
        bad = np.flatnonzero((ep > c.max_position_error_m) | (er > c.max_rotation_error_rad))
        if len(bad):
            i = int(bad[0])
            raise PlanError("ik_residual", f"{self._where(i, m)}: the fork tip stays {ep[i] * 1e3:.2f} mm and "
                                           f"{math.degrees(er[i]):.2f}° from its target (limits "
                                           f"{c.max_position_error_m * 1e3:g} mm, "
                                           f"{math.degrees(c.max_rotation_error_rad):g}°): out of reach",
                            waypoint=i, value_m=float(ep[i]), value_rad=float(er[i]),
                            limit_m=c.max_position_error_m, limit_rad=c.max_rotation_error_rad, failed=len(bad))

    def _check_inside(self, q: np.ndarray, what: str, margin: float, m: int = 0) -> tuple[float, str]:
        """Smallest margin to a position limit over q (n, 7); PlanError if below `margin`."""
        limited = np.isfinite(self._lo)
        if not limited.any():
            return math.inf, ""
        room = np.minimum(q - self._lo, self._hi - q)[:, limited]  # (n, k)
        i, k = np.unravel_index(int(np.argmin(room)), room.shape)
        j = int(np.flatnonzero(limited)[k])
        if room[i, k] < margin:
            where = self._where(int(i), m) if what == "waypoint" else what
            limit = self._lo[j] if q[i, j] - self._lo[j] < self._hi[j] - q[i, j] else self._hi[j]
            raise PlanError("joint_limit", f"{where}, {JOINT_NAMES[j]}: {q[i, j]:.4f} rad is within {margin:g} rad "
                                           f"of its limit {limit:.4f} rad", waypoint=int(i), joint=JOINT_NAMES[j],
                            value=float(q[i, j]), limit=float(limit))
        return float(room[i, k]), JOINT_NAMES[j]
