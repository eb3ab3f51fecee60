"""The planner's IK stated from its equations, with Pinocchio's kinematics and numpy's solve: the test oracle
of services/planner/ik.py (whose iteration runs in C, _native.c, on its own forward kinematics).

For each target pose (p_t, R_t) in turn, from the previous waypoint's angles (the first from q_start):

    e   = [p_t - p(q);  log3(R_t R(q)^T)]                the tip's error in base axes
    stop when |e_p| <= stop_position_m and |e_R| <= stop_rotation_rad, or after max_iterations
    J   = the tip's Jacobian in base axes (Pinocchio, LOCAL_WORLD_ALIGNED), a joint's column zeroed once it
          has been stopped at its margin during this waypoint
    n   = k (mid - q)^3,  k = 4 centring_gain / (hi - lo)^2   the pull of a limited joint to mid-range
                                                               (zero for the joints J has dropped)
    dq  = J^T (J J^T + damping^2 I)^-1 (e - J n) + n            damped least squares, the pull in J's null space
    dq  = dq * min(1, max_step_rad / max|dq|)
    q   = clip(q + dq, lo + margin_rad, hi - margin_rad)       (unlimited joints: no clip)

The oracle's own inputs are the chain's limits and the IKConfig; nothing of ik.py but its result type.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from curvvae.robot.kinematics import Kinematics
from services.planner.ik import IKConfig, IKResult


def solve_path(kin: Kinematics, positions: np.ndarray, rotations: np.ndarray, q_start: np.ndarray,
               config: IKConfig = IKConfig(), give_up: tuple[float, float] | None = None) -> IKResult:
    """Joint angles for each (position (3,), rotation (3, 3)) target in turn, from `q_start`; with `give_up`
    (position m, rotation rad), the waypoints after the first one left further than that keep its angles and
    an infinite residual."""
    a = kin.limits.arrays()
    lo, hi = a["position_lo_rad"], a["position_hi_rad"]
    limited = np.isfinite(lo) & np.isfinite(hi)
    lo_m = np.where(limited, lo + config.margin_rad, -np.inf)
    hi_m = np.where(limited, hi - config.margin_rad, np.inf)
    lo, hi = np.where(limited, lo, -1.0), np.where(limited, hi, 1.0)  # (an unlimited joint has no pull)
    mid = np.where(limited, (lo + hi) / 2, 0.0)
    k = np.where(limited, 4.0 * config.centring_gain / (hi - lo) ** 2, 0.0)
    n_targets = len(positions)
    out = IKResult(np.zeros((n_targets, 7)), np.zeros(n_targets), np.zeros(n_targets),
                   np.zeros(n_targets, dtype=np.int64))
    q = np.clip(np.asarray(q_start, dtype=np.float64), lo_m, hi_m)
    for i in range(n_targets):
        free = np.ones(7)  # 0 for a joint stopped at its margin during this waypoint
        it = 0
        while True:
            M, J = kin.tip_jacobian(q)
            e = np.concatenate([positions[i] - M.translation, pin.log3(rotations[i] @ M.rotation.T)])
            e_p, e_r = np.linalg.norm(e[:3]), np.linalg.norm(e[3:])
            if (e_p <= config.stop_position_m and e_r <= config.stop_rotation_rad) or it >= config.max_iterations:
                break
            J = J * free
            pull = free * k * (mid - q) ** 3
            dq = J.T @ np.linalg.solve(J @ J.T + config.damping ** 2 * np.eye(6), e - J @ pull) + pull
            step = np.abs(dq).max()
            if step > config.max_step_rad:
                dq *= config.max_step_rad / step
            stopped = (q + dq < lo_m) | (q + dq > hi_m)
            free[stopped] = 0.0
            q = np.clip(q + dq, lo_m, hi_m)
            it += 1
        out.q_rad[i], out.position_error_m[i], out.rotation_error_rad[i], out.iterations[i] = q, e_p, e_r, it
        if give_up is not None and (e_p > give_up[0] or e_r > give_up[1]):
            out.q_rad[i + 1:] = q
            out.position_error_m[i + 1:] = out.rotation_error_rad[i + 1:] = np.inf
            break
    return out
