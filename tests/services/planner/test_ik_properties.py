"""Properties of the planner's IK (services/planner/ik.py) over poses hypothesis draws: a reachable pose near
the start is reached (within what the planner accepts), the residual it reports is the tip's true error (Pinocchio's kinematics), and no
limited joint ever leaves its range less the margin, whatever the target."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from curvvae.robot.kinematics import Kinematics
from services.planner import ik
from services.planner.config import PlannerSettings
from services.planner.core import PlannerConfig

CONFIG = ik.IKConfig()
ACCEPT = PlannerConfig()
PROPERTY = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                             HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def kin():
    return Kinematics(PlannerSettings().robot.mount())


def _inside(kin: Kinematics, rng: np.random.Generator, room: float) -> np.ndarray:
    """Random angles at least `room` inside every limited joint's range less the margin."""
    a = kin.limits.arrays()
    lo, hi = a["position_lo_rad"], a["position_hi_rad"]
    limited = np.isfinite(lo)
    pad = CONFIG.margin_rad + room
    return np.where(limited, rng.uniform(np.where(limited, lo + pad, 0), np.where(limited, hi - pad, 1)),
                    rng.uniform(-np.pi, np.pi, 7))


def _residual(kin: Kinematics, q: np.ndarray, p: np.ndarray, R: np.ndarray) -> tuple[float, float]:
    M = kin.tip_pose(q)
    return float(np.linalg.norm(p - M.translation)), float(np.linalg.norm(pin.log3(R @ M.rotation.T)))


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), distance=st.floats(0.0, 0.1))
def test_a_reachable_pose_near_the_start_is_reached_and_its_residual_is_the_true_one(kin, seed, distance):
    rng = np.random.default_rng(seed)
    q_goal = _inside(kin, rng, 0.2)
    M = kin.tip_pose(q_goal)
    start = q_goal + distance * rng.uniform(-1.0, 1.0, 7)
    r = ik.solve_path(kin, M.translation[None], M.rotation[None], start, CONFIG)
    # within what the planner accepts of a waypoint (the solver's own stop thresholds are 100 times tighter,
    # and a pose where the null-space pull and the task compete may end its iterations just above them)
    assert r.position_error_m[0] <= ACCEPT.max_position_error_m
    assert r.rotation_error_rad[0] <= ACCEPT.max_rotation_error_rad
    e_p, e_r = _residual(kin, r.q_rad[0], M.translation, M.rotation)
    # the C's kinematics against Pinocchio's: rounding along a chain of seven joints, ~1e-15 m and rad
    assert abs(e_p - r.position_error_m[0]) <= 1e-12 and abs(e_r - r.rotation_error_rad[0]) <= 1e-9


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 6), reach=st.floats(0.1, 1.5))
def test_no_limited_joint_leaves_its_range_less_the_margin_whatever_the_target(kin, seed, n, reach):
    rng = np.random.default_rng(seed)
    home = kin.tip_pose(_inside(kin, rng, 0.0)).translation
    positions = home + rng.uniform(-reach, reach, (n, 3))  # reachable or not
    rotations = np.stack([pin.exp3(rng.normal(0.0, 1.5, 3)) for _ in range(n)])
    r = ik.solve_path(kin, positions, rotations, _inside(kin, rng, 0.0), CONFIG)
    a = kin.limits.arrays()
    lo, hi = a["position_lo_rad"] + CONFIG.margin_rad, a["position_hi_rad"] - CONFIG.margin_rad
    limited = np.isfinite(lo)
    assert np.all(r.q_rad[:, limited] >= lo[limited]) and np.all(r.q_rad[:, limited] <= hi[limited])
    for i in range(n):  # every reported residual is the true one, converged or not
        e_p, e_r = _residual(kin, r.q_rad[i], positions[i], rotations[i])
        assert abs(e_p - r.position_error_m[i]) <= 1e-12 and abs(e_r - r.rotation_error_rad[i]) <= 1e-9
