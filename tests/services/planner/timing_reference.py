"""The references the planner's timing is measured against: tests and bench/planning_speed.py use these.

    toppra_duration   TOPP-RA's time-optimal duration of the same JointPath under velocity and acceleration
                      limits (toppra, Pham & Pham 2018); no jerk limit, so no jerk-limited timing can beat it
    ruckig_duration   Ruckig's time-optimal duration of a straight rest-to-rest joint move under velocity,
                      acceleration and jerk limits: exactly what the best jerk-limited timing of a line takes
    pace_ratio        how far over the limits joint waypoints go when timed exactly as requested (a natural
                      cubic spline in time through them): <= 1 where the limits allow the request

Neither is shipped: the planner's own timing is services/planner/timing.py.
"""

from __future__ import annotations

import logging

import numpy as np

from services.planner.timing import JointPath

TOPPRA_GRID = 1000  # grid points along the path: finer than the planner's, so the reference is the lower one


def toppra_duration(path: JointPath, v_max: np.ndarray, a_max: np.ndarray, s_from: float = 0.0,
                    s_to: float | None = None, sd_end: float = 0.0, grid: int = TOPPRA_GRID) -> float:
    """Time-optimal duration along path from s_from to s_to (default: all of it), from rest to path speed sd_end."""
    import toppra
    import toppra.algorithm
    import toppra.constraint as constraint

    logging.getLogger("toppra").setLevel(logging.ERROR)
    hi = path.length if s_to is None else s_to

    class _Path(toppra.interpolator.AbstractGeometricPath):
        def __call__(self, s, order=0):
            out = path.derivatives(np.atleast_1d(np.asarray(s, dtype=np.float64)), (order,))[0]
            return out if np.ndim(s) else out[0]

        @property
        def dof(self):
            return path.dof

        @property
        def path_interval(self):
            return np.array([s_from, hi])

    geometric = _Path()
    velocity = constraint.JointVelocityConstraint(np.stack([-v_max, v_max], axis=1))
    acceleration = constraint.JointAccelerationConstraint(
        np.stack([-a_max, a_max], axis=1), discretization_scheme=constraint.DiscretizationType.Interpolation)
    algorithm = toppra.algorithm.TOPPRA([velocity, acceleration], geometric,
                                        gridpoints=np.linspace(s_from, hi, grid), parametrizer="ParametrizeConstAccel")
    trajectory = algorithm.compute_trajectory(0.0, sd_end)
    if trajectory is None:
        raise RuntimeError("toppra found no parameterisation")
    return float(trajectory.duration)


def ruckig_duration(q0: np.ndarray, q1: np.ndarray, v_max: np.ndarray, a_max: np.ndarray, jerk: float) -> float:
    """The time-optimal jerk-limited duration of the straight move q0 -> q1, rest to rest (phase-synchronised)."""
    from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

    dof = len(q0)
    otg, inp, trajectory = Ruckig(dof), InputParameter(dof), Trajectory(dof)
    inp.current_position, inp.target_position = list(map(float, q0)), list(map(float, q1))
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0] * dof
    inp.max_velocity, inp.max_acceleration = list(map(float, v_max)), list(map(float, a_max))
    inp.max_jerk = [float(jerk)] * dof
    inp.synchronization = Synchronization.Phase  # a straight line in joint space
    if otg.calculate(inp, trajectory) not in (Result.Working, Result.Finished):
        raise RuntimeError("Ruckig failed")
    return float(trajectory.duration)


def pace_ratio(q: np.ndarray, t_s: np.ndarray, v_max: np.ndarray, a_max: np.ndarray, jerk: float) -> float:
    """The largest of velocity, acceleration and jerk over their limits for q (n, d) passed at times t_s (n,)."""
    from scipy.interpolate import CubicSpline

    spline = CubicSpline(t_s, q, bc_type="natural")
    t = np.linspace(t_s[0], t_s[-1], int((t_s[-1] - t_s[0]) * 1000) + 2)
    return float(max((np.abs(spline(t, 1)) / v_max).max(), (np.abs(spline(t, 2)) / a_max).max(),
                     np.abs(spline(t, 3)).max() / jerk))
