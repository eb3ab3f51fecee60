"""The numpy statement of the planner's IK (services/planner/ik.py, run in C by _native.c): the test oracle.

Pinocchio's kinematics (Kinematics.tip_jacobian) and numpy's solve, step for step the algorithm of
ik.py's docstring; test_ik.py holds the C solver to it.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from curvvae.robot.kinematics import Kinematics
from services.planner.ik import IKConfig, IKResult, _limit_terms


def solve_path(kin: Kinematics, positions: np.ndarray, rotations: np.ndarray, q_start: np.ndarray,
               config: IKConfig = IKConfig(), give_up: tuple[float, float] | None = None) -> IKResult:
    """Joint angles for each (position (3,), rotation (3, 3)) target in turn, from `q_start`.

    give_up (position m, rotation rad): stop at the first waypoint left further than this from its
    target; the waypoints after it keep its angles and an infinite residual (the caller refuses such a
    path anyway, and the rest of it is where a failed path spends most of its iterations).
    """
    # the limit terms are inputs of the algorithm, not part of it: the same arrays the C iteration gets
    lo_m, hi_m, mid, pull_gain = _limit_terms(kin.limits, config)
    lam2_I = config.damping ** 2 * np.eye(6)
    n = len(positions)
    out = IKResult(np.zeros((n, 7)), np.zeros(n), np.zeros(n), np.zeros(n, dtype=int))
    q = np.minimum(np.maximum(np.asarray(q_start, dtype=np.float64), lo_m), hi_m)
    e = np.zeros(6)
    M, J = kin.tip_jacobian(q)  # each waypoint starts where the last one ended, with its pose and Jacobian
    for i in range(n):
        p_t, R_t = positions[i], rotations[i]
        it = 0
        free = None  # joints pinned at a limit while the task pushes them outward drop out (column -> 0)
        while True:
            e[:3] = p_t - M.translation
            e[3:] = pin.log3(R_t @ M.rotation.T)
            ep, er = math.sqrt(e[:3] @ e[:3]), math.sqrt(e[3:] @ e[3:])
            if (ep <= config.stop_position_m and er <= config.stop_rotation_rad) or it >= config.max_iterations:
                break
            Jf = J if free is None else J * free
            d = mid - q
            pull = pull_gain * d * (d * d) if free is None else free * pull_gain * d * (d * d)
            # damped least squares on the tip task, plus the pull in its null space
            dq = Jf.T @ np.linalg.solve(Jf @ Jf.T + lam2_I, e - Jf @ pull) + pull
            step = np.abs(dq).max()
            if step > config.max_step_rad:
                dq *= config.max_step_rad / step
            q_new = q + dq
            pinned = (q_new < lo_m) | (q_new > hi_m)
            if pinned.any():
                free = np.where(pinned, 0.0, 1.0) if free is None else np.where(pinned, 0.0, free)
                q = np.minimum(np.maximum(q_new, lo_m), hi_m)
            else:
                q = q_new
            M, J = kin.tip_jacobian(q)
            it += 1
        out.q_rad[i], out.position_error_m[i], out.rotation_error_rad[i], out.iterations[i] = q, ep, er, it
        if give_up is not None and (ep > give_up[0] or er > give_up[1]):
            out.q_rad[i + 1:] = q
            out.position_error_m[i + 1:] = out.rotation_error_rad[i + 1:] = np.inf
            break
    return out
