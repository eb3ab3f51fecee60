"""Fork-tip waypoints in the robot's base frame: the learned motion placed at the food, plus an approach.

The model's trajectories live in the demonstrations' frame, aligned so the
impact point is at X/Y = 0 and the lowest point at Z = 0 (docs/dataset.md, step 8).
`place` puts that frame at the food (a position and a heading in the base
frame). The approach to the trajectory's start: a straight lift when the fork
is low (`descent` run upward), `transfer`, a
joint-space move from wherever the arm is to its pose `height_m` above the
start (free space: no Cartesian path is needed, and joint space never meets a
limit between two feasible poses), then `descent`, straight down onto the
start, so the prongs never drag across the food.

Pure numpy: no Zenoh, no robot state of its own (the planner passes the arm's pose in).
"""

from __future__ import annotations

import math

import numpy as np


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def place(poses: np.ndarray, food_xyz_m, food_yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(n, 7) poses (x, y, z, qw, qx, qy, qz) in the data frame -> (n, 3) positions, (n, 3, 3) rotations in base."""
    c, s = math.cos(food_yaw_rad), math.sin(food_yaw_rad)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p = poses[:, :3] @ Rz.T + np.asarray(food_xyz_m, dtype=np.float64)
    R = Rz @ quat_wxyz_to_matrix(poses[:, 3:7])
    return p, R


def descent(p_start: np.ndarray, R_start: np.ndarray, *, height_m: float, step_m: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints straight down onto the start from `height_m` above it (start excluded), orientation held.

    Returns (m, 3) positions and (m, 3, 3) rotations, the first `height_m` above the start.
    """
    n = int(math.ceil(height_m / step_m)) if height_m > 0 else 0
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 3, 3))
    heights = height_m * (1.0 - np.arange(n) / n)  # height_m, ..., > 0
    p = p_start[None, :] + heights[:, None] * np.array([0.0, 0.0, 1.0])
    return p, np.repeat(R_start[None], n, axis=0)


def transfer(q_from: np.ndarray, q_to: np.ndarray, step_rad: float) -> np.ndarray:
    """Joint waypoints strictly between q_from and q_to, linear in joint space, at most `step_rad` apart.

    Neither end is included: q_from is where the arm already is, q_to the first waypoint of what
    follows. (0, 7) when one step covers the move.
    """
    n = int(math.ceil(np.abs(q_to - q_from).max() / step_rad))
    a = (np.arange(1, max(n, 1)) / max(n, 1))[:, None]
    return q_from[None, :] + a * (q_to - q_from)[None, :]


def unwrap(q: np.ndarray, near: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """q with each continuous joint (lo = -inf) moved by whole turns to lie within π of `near`."""
    cont = ~np.isfinite(lo)
    out = q.copy()
    out[cont] = near[cont] + (q[cont] - near[cont] + np.pi) % (2 * np.pi) - np.pi
    return out
