"""Limit checks: refused trajectories and implausible states are named by waypoint, joint, value and limit."""

from __future__ import annotations

import numpy as np
import pytest

from curvvae.robot.gen3 import GEN3_LIMITS, HOME_Q_RAD
from services.rt_controller.interpolation import PreparedTrajectory
from services.rt_controller.kernel import Kernel
from services.rt_controller.safety import StateCheck, check_start, check_trajectory

from .oracle import LawKernel

HOME = np.array(HOME_Q_RAD)
VMAX = GEN3_LIMITS.velocity_rad_s[0]


def _traj(q, t) -> PreparedTrajectory:
    return PreparedTrajectory("t", np.asarray(q, float), np.asarray(t, float))


def _steady(n=8, dt=0.1) -> tuple[np.ndarray, np.ndarray]:
    return np.tile(HOME, (n, 1)), np.arange(1, n + 1) * dt


def test_a_waypoint_beyond_a_position_limit_is_named_with_joint_value_and_limit():
    q, t = _steady()
    q[3, 1] = 2.5  # joint_2's upper limit is 2.41
    v = check_trajectory(_traj(q, t), GEN3_LIMITS)
    assert (v.code, v.waypoint, v.joint, v.value, v.limit, v.bound) == ("position_limit", 3, "joint_2", 2.5, 2.41,
                                                                        "upper")
    assert v.message() == "waypoint 3 joint_2 position 2.5 rad is above the upper limit 2.41 rad"
    q, t = _steady()
    q[5, 5] = -2.3  # joint_6 lower limit -2.23
    v = check_trajectory(_traj(q, t), GEN3_LIMITS)
    assert (v.waypoint, v.joint, v.bound, v.limit) == (5, "joint_6", "lower", -2.23)
    assert "below the lower limit -2.23 rad" in v.message()


def test_continuous_joints_have_no_position_limit():
    q, t = _steady()
    q[:, [0, 2, 4, 6]] = 12.0  # far beyond ±π, at every waypoint (so no speed between them)
    assert check_trajectory(_traj(q, t), GEN3_LIMITS) is None


def test_a_speed_between_consecutive_waypoints_above_the_limit_is_named():
    q, t = _steady()
    q[5:, 3] += 0.1  # joint_4 moves 0.1 rad in 0.1 s between waypoints 4 and 5: 1.0 rad/s
    v = check_trajectory(_traj(q, t), GEN3_LIMITS)
    assert (v.code, v.waypoint, v.joint, v.limit) == ("velocity_limit", 5, "joint_4", VMAX)
    assert v.value == pytest.approx(1.0)
    assert v.message().startswith("waypoint 5 (from waypoint 4) joint_4 speed 1 rad/s exceeds the limit 0.8727")


def test_a_trajectory_planned_exactly_at_the_speed_limit_is_accepted():
    q, t = _steady()
    q[:, 0] += np.arange(8) * VMAX * 0.1  # joint_1 at exactly 0.8727 rad/s
    assert check_trajectory(_traj(q, t), GEN3_LIMITS) is None


def test_the_speed_from_the_current_position_to_the_first_waypoint_is_checked():
    q, t = _steady()
    q[:, 6] += 0.2  # joint_7 must move 0.2 rad in the first 0.1 s
    traj = _traj(q, t)
    assert check_trajectory(traj, GEN3_LIMITS) is None  # between waypoints it is still
    v = check_start(traj, HOME, GEN3_LIMITS)
    assert (v.code, v.waypoint, v.joint, v.limit) == ("start_velocity", 0, "joint_7", VMAX)
    assert v.value == pytest.approx(2.0)
    assert "waypoint 0 (from the current position) joint_7 speed 2 rad/s exceeds the limit" in v.message()
    assert check_start(traj, HOME + np.array([0, 0, 0, 0, 0, 0, 0.15]), GEN3_LIMITS) is None


@pytest.mark.parametrize("kernel", [Kernel, LawKernel], ids=["c", "law"])
def test_implausible_measured_states_are_named(kernel):
    k = kernel()
    check = StateCheck(GEN3_LIMITS, position_tolerance_rad=0.05, velocity_fault_rad_s=2.0, kernel=k)

    def at(q, dq):
        k.q[:], k.dq[:] = q, dq
        return check.check()

    assert at(HOME, np.zeros(7)) is None
    q = HOME.copy()
    q[3] = -2.72  # joint_4 lower limit -2.66, tolerance 0.05
    v = at(q, np.zeros(7))
    assert (v.code, v.joint, v.bound) == ("state_position", "joint_4", "lower")
    assert v.limit == pytest.approx(-2.71)
    q[3] = -2.70  # within the tolerance
    assert at(q, np.zeros(7)) is None
    q[5] = 2.4  # joint_6 upper limit 2.23
    v = at(q, np.zeros(7))
    assert (v.code, v.joint, v.bound, v.value) == ("state_position", "joint_6", "upper", 2.4)
    dq = np.zeros(7)
    dq[4] = -2.5
    dq[1] = 2.1  # above the threshold too, but joint_5 is the fastest
    v = at(HOME, dq)
    assert (v.code, v.joint, v.value, v.limit) == ("state_velocity", "joint_5", -2.5, 2.0)
    assert v.message() == "joint_5 speed -2.5 rad/s exceeds the limit 2 rad/s"
