"""The tracking figures of one execution, from what a recording holds: the same numbers live and from the file.

"Planned" is the forward kinematics of the controller trajectory's learned waypoints (so the figures
measure execution, not the IK's sub-millimetre residual); "executed" is the robot's fork-tip pose at each
waypoint's time, counted from when the trajectory reached the recorder; every time is the recorder's
receive time, so the figures hold whatever the senders' clocks are.
"""

from __future__ import annotations

import numpy as np

# how closely a free-running execution must follow its plan to count as done: the tines have to land on
# a 3 cm slice where the plan puts them (docs/reproduction.md, section 5); the demo's table and a recording's
# figures are judged by the same goals
GOALS = {"rms_mm": 5.0, "max_mm": 10.0, "rms_deg": 3.0, "final_mm": 2.0}
SETTLE_S = 0.5  # after the last waypoint's time, before the final error is read

__all__ = ["tip_figures", "GOALS", "SETTLE_S", "planned_tips"]


def planned_tips(q_rad: np.ndarray, kin=None) -> tuple[np.ndarray, np.ndarray]:
    """Fork-tip positions (N, 3) and unit quaternions wxyz (N, 4) of joint waypoints (N, 7)."""
    from curvvae.robot.kinematics import Kinematics, quat_wxyz

    kin = kin or Kinematics()
    poses = [kin.tip_pose(q) for q in np.asarray(q_rad)]
    return np.array([M.translation for M in poses]), np.array([quat_wxyz(M.rotation) for M in poses])


def _angle_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    dot = np.abs(np.sum(q1 * q2, axis=-1)) / (np.linalg.norm(q1, axis=-1) * np.linalg.norm(q2, axis=-1))
    return np.degrees(2 * np.arccos(np.clip(dot, -1.0, 1.0)))


def tip_figures(t0_s: float, time_to_goal_s: np.ndarray, n_approach: int, p_plan: np.ndarray, quat_plan: np.ndarray,
                t_s: np.ndarray, p: np.ndarray, quat: np.ndarray) -> dict[str, float]:
    """Fork-tip error at each learned waypoint's time (t0_s + time_to_goal_s) and after settling.

    p_plan / quat_plan: the planned tip at every waypoint (N, 3) / (N, 4); t_s, p, quat: the robot's states.
    Keys as the demo's table: rms_mm, max_mm, rms_deg, max_deg, final_mm, final_deg, planned_s.
    """
    ttg = np.asarray(time_to_goal_s)
    idx = np.arange(n_approach, len(ttg))
    if len(t_s) == 0 or len(idx) == 0:
        return {}
    at = np.clip(np.searchsorted(t_s, t0_s + ttg[idx]), 0, len(t_s) - 1)
    err_mm = np.linalg.norm(p[at] - p_plan[idx], axis=1) * 1e3
    err_deg = _angle_deg(quat[at], quat_plan[idx])
    end = min(int(np.searchsorted(t_s, t0_s + ttg[-1] + SETTLE_S)), len(t_s) - 1)
    return {"planned_s": float(ttg[-1]), "rms_mm": float(np.sqrt(np.mean(err_mm ** 2))), "max_mm": float(err_mm.max()),
            "rms_deg": float(np.sqrt(np.mean(err_deg ** 2))), "max_deg": float(err_deg.max()),
            "final_mm": float(np.linalg.norm(p[end] - p_plan[-1]) * 1e3),
            "final_deg": float(_angle_deg(quat[end], quat_plan[-1]))}
