"""Fork-tip poses -> joint angles: damped least squares on the tip frame, warm-started waypoint by waypoint.

For each target the solver starts from the previous waypoint's solution (so
consecutive waypoints stay on one IK branch and continuous joints never wrap),
iterates dq = Jᵀ(JJᵀ + λ²I)⁻¹ e with e = [position error; rotation error]
in base axes (Pinocchio's LOCAL_WORLD_ALIGNED Jacobian, so the two agree),
limits each step, and keeps limited joints `margin_rad` inside their range. A
null-space term nudges limited joints toward mid-range, which keeps margins
for the next waypoint without disturbing the tip.

The residual of every waypoint is returned; judging it (≤ 1 mm, ≤ 1°) is
the caller's job, so a failure can name its waypoint.

The iteration runs in C (_native.c, one implementation: the chain's forward kinematics and tip Jacobian
in base axes, as Pinocchio's LOCAL_WORLD_ALIGNED one, log3, a 6x6 Cholesky solve), called with every
argument by name; its numpy statement with Pinocchio's kinematics is the test oracle
(tests/services/planner/ik_oracle.py), and the two agree to rounding. As numpy, an iteration costs about
a hundred times the C one, and a plan's hundreds of them would be most of its time (setup.py: the
planning figure that needs it).
"""

from __future__ import annotations

import dataclasses
import weakref

import numpy as np

from curvvae.native import require
from curvvae.robot.gen3 import N_JOINTS
from curvvae.robot.kinematics import Kinematics

_native = require("services.planner._native", "the planner's inverse kinematics")


@dataclasses.dataclass(frozen=True)
class IKConfig:
    damping: float = 1e-3  # λ: the regularisation that keeps steps finite near singularities
    max_iterations: int = 60
    max_step_rad: float = 0.2  # per iteration, largest joint change
    stop_position_m: float = 1e-5  # iterate until this close ...
    stop_rotation_rad: float = 1e-4  # ... or out of iterations
    margin_rad: float = 0.05  # limited joints stay this far inside their limits
    centring_gain: float = 0.05  # null-space pull of limited joints toward mid-range


@dataclasses.dataclass
class IKResult:
    q_rad: np.ndarray  # (n, 7)
    position_error_m: np.ndarray  # (n,) |p_target - p|
    rotation_error_rad: np.ndarray  # (n,) angle of R_target Rᵀ
    iterations: np.ndarray  # (n,)


def solve_path(kin: Kinematics, positions: np.ndarray, rotations: np.ndarray, q_start: np.ndarray,
               config: IKConfig = IKConfig(), give_up: tuple[float, float] | None = None) -> IKResult:
    """Joint angles for each (position (3,), rotation (3, 3)) target in turn, from `q_start`.

    give_up (position m, rotation rad): stop at the first waypoint left further than this from its
    target; the waypoints after it keep its angles and an infinite residual (the caller refuses such a
    path anyway, and the rest of it is where a failed path spends most of its iterations).
    """
    placement, tip = chain(kin)
    lo_m, hi_m, mid, pull_gain = limit_terms(kin, config)
    positions = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 3)
    n = len(positions)
    rotations = np.ascontiguousarray(rotations, dtype=np.float64).reshape(n, 3, 3)
    q_start = np.ascontiguousarray(q_start, dtype=np.float64).reshape(N_JOINTS)
    out = IKResult(np.zeros((n, N_JOINTS)), np.zeros(n), np.zeros(n), np.zeros(n, dtype=np.int64))
    gp, gr = (-1.0, -1.0) if give_up is None else (float(give_up[0]), float(give_up[1]))
    _native.solve_path(placement=placement, tip=tip, positions=positions, rotations=rotations, q_start=q_start,
                       lo=lo_m, hi=hi_m, mid=mid, pull_gain=pull_gain, damping=float(config.damping),
                       max_iterations=int(config.max_iterations), max_step_rad=float(config.max_step_rad),
                       stop_position_m=float(config.stop_position_m),
                       stop_rotation_rad=float(config.stop_rotation_rad), give_up_position_m=gp,
                       give_up_rotation_rad=gr, out_q=out.q_rad, out_position_error_m=out.position_error_m,
                       out_rotation_error_rad=out.rotation_error_rad, out_iterations=out.iterations)
    return out


def limit_terms(kin: Kinematics, config: IKConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per joint: the range the solver keeps (lo + margin, hi - margin; ±inf for unlimited joints), the
    mid-range, and the gain of the null-space pull toward it, (mid - q) (q - mid)^2 * gain: grows near a limit.
    Computed once per arm and configuration (read-only arrays)."""
    per_kin = _TERMS.setdefault(kin, {})
    got = per_kin.get((kin.limits, config))
    if got is None:
        got = per_kin[(kin.limits, config)] = _limit_terms(kin.limits, config)
    return got


def _limit_terms(limits, config: IKConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    a = limits.arrays()
    lo, hi = a["position_lo_rad"], a["position_hi_rad"]
    limited = np.isfinite(lo) & np.isfinite(hi)
    lo_m = np.where(limited, lo + config.margin_rad, -np.inf)
    hi_m = np.where(limited, hi - config.margin_rad, np.inf)
    lo0, hi0 = np.where(limited, lo, 0.0), np.where(limited, hi, 1.0)
    mid = (lo0 + hi0) / 2
    pull_gain = np.where(limited, 4.0 * config.centring_gain / (hi0 - lo0) ** 2, 0.0)
    out = (lo_m, hi_m, mid, pull_gain)
    for x in out:
        x.setflags(write=False)
    return out


_CHAINS: "weakref.WeakKeyDictionary[Kinematics, tuple[np.ndarray, np.ndarray]]" = weakref.WeakKeyDictionary()
_TERMS: "weakref.WeakKeyDictionary[Kinematics, dict]" = weakref.WeakKeyDictionary()
_Z_JOINTS = ("JointModelRZ", "JointModelRUBZ")  # revolute about the joint frame's z, bounded or continuous


def chain(kin: Kinematics) -> tuple[np.ndarray, np.ndarray]:
    """The serial chain the C solver walks: per joint its placement in its parent's frame (7, 12: rotation
    row-major, then translation), and the tip frame in the last joint's (12,). ValueError for a model that
    is not seven revolute joints about z in one chain with the tip on the last (the Gen3 is)."""
    got = _CHAINS.get(kin)
    if got is not None:
        return got
    m = kin.model
    if m.njoints != N_JOINTS + 1:
        raise ValueError(f"the IK solves a chain of {N_JOINTS} joints, the model has {m.njoints - 1}")
    rows = []
    for j in range(1, m.njoints):
        kind = m.joints[j].shortname()
        if kind not in _Z_JOINTS or m.parents[j] != j - 1:
            raise ValueError(f"the IK solves a serial chain of revolute joints about z; joint {m.names[j]!r} is "
                             f"{kind} on parent {m.parents[j]}")
        P = m.jointPlacements[j]
        rows.append(np.r_[P.rotation.reshape(9), P.translation])
    frame = m.frames[kin.tip_id]
    if frame.parentJoint != N_JOINTS:
        raise ValueError(f"the IK expects the tip frame on joint {N_JOINTS}, it is on {frame.parentJoint}")
    got = (np.ascontiguousarray(rows, dtype=np.float64),
           np.ascontiguousarray(np.r_[frame.placement.rotation.reshape(9), frame.placement.translation]))
    for a in got:
        a.setflags(write=False)
    _CHAINS[kin] = got
    return got
