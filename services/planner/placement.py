"""Fork-tip waypoints in the robot's base frame: the learned motion placed at the food, plus an approach.

The model's trajectories live in the demonstrations' frame, aligned so the
impact point is at X/Y = 0 and the lowest point at Z = 0 (food_dataset.md).
`place` puts that frame at the food (a position and a heading in the base
frame). `approach` builds the path from wherever the fork tip is now to the
trajectory's start: over to a point `height_m` above the start (orientation
interpolated on the way), then straight down onto it, so the prongs never drag
across the food.

Pure numpy + Pinocchio's SE3 helpers: no Zenoh, no robot state of its own.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin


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


def approach(p_now: np.ndarray, R_now: np.ndarray, p_start: np.ndarray, R_start: np.ndarray, *,
             height_m: float, step_m: float, step_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints from the current tip pose to the start (excluded), coming down from `height_m` above it.

    Steps are at most `step_m` of travel and `step_rad` of rotation each, so the
    waypoints are dense enough for the Jacobian conversion to track them.
    Returns (m, 3) positions and (m, 3, 3) rotations; m = 0 if already at the start.
    """
    above = p_start + np.array([0.0, 0.0, height_m])
    legs = []
    # leg 1: over to the point above the start, turning into the start orientation on the way
    turn = float(np.linalg.norm(pin.log3(R_start @ R_now.T)))
    n1 = max(int(math.ceil(max(np.linalg.norm(above - p_now) / step_m, turn / step_rad))), 0)
    if n1:
        w = pin.log3(R_start @ R_now.T)  # world-axes rotation vector taking R_now to R_start
        for k in range(1, n1 + 1):
            a = k / n1
            legs.append((p_now + a * (above - p_now), pin.exp3(a * w) @ R_now))
    # leg 2: straight down onto the start, orientation held
    n2 = int(math.ceil(height_m / step_m))
    for k in range(1, n2):
        legs.append((above + (k / n2) * (p_start - above), R_start))
    if not legs:
        return np.zeros((0, 3)), np.zeros((0, 3, 3))
    return np.array([p for p, _ in legs]), np.array([R for _, R in legs])
