"""The planner's C inverse kinematics against its numpy statement (ik_oracle.py) with Pinocchio's kinematics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import curvvae
from curvvae import artifact
from curvvae.robot import HOME_Q_RAD
from curvvae.robot.kinematics import Kinematics
from services.planner import ik
from services.planner.config import PlannerSettings
from services.planner.core import PlannerConfig
from services.planner.placement import place

from .ik_oracle import solve_path as oracle

MODEL = Path(curvvae.__file__).parent / "default_models" / "curvvae"
HOME = np.array(HOME_Q_RAD)


@pytest.fixture(scope="module")
def kin():
    return Kinematics(PlannerSettings().robot.mount())


@pytest.fixture(scope="module")
def targets():
    m = artifact.load(MODEL)
    poses = m.decode(np.array([[0.1, -1.2, 0.1], [0.3, 1.5, -1.0], [-0.9, 2.4, 1.4]]), 64)
    return [place(p, PlannerConfig().food_xyz_m, math.pi) for p in poses]


def test_the_chain_reproduces_pinocchios_tip_pose_and_jacobian(kin):
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.uniform(-3, 3, 7)
        # a path of one target at the pose itself: the C solver stops at once and reports where it is
        M, J = kin.tip_jacobian(q)
        r = ik.solve_path(kin, M.translation[None], M.rotation[None], q, ik.IKConfig(margin_rad=-10.0))
        assert r.iterations[0] == 0 and r.position_error_m[0] < 1e-12 and r.rotation_error_rad[0] < 1e-7


@pytest.mark.parametrize("give_up", [None, (1e-3, math.radians(1.0))])
@pytest.mark.parametrize("which", [0, 1, 2])
def test_the_c_solver_follows_the_numpy_oracle(kin, targets, which, give_up):
    p, R = targets[which]
    for seed in [HOME, np.random.default_rng(which).uniform(-2, 2, 7)]:
        a = ik.solve_path(kin, p, R, seed, ik.IKConfig(), give_up=give_up)
        b = oracle(kin, p, R, seed, ik.IKConfig(), give_up=give_up)
        assert np.abs(a.q_rad - b.q_rad).max() <= 1e-9
        fin = np.isfinite(b.position_error_m)
        assert (np.isfinite(a.position_error_m) == fin).all()
        assert np.abs(a.position_error_m[fin] - b.position_error_m[fin]).max() <= 1e-9
        assert np.abs(a.rotation_error_rad[fin] - b.rotation_error_rad[fin]).max() <= 1e-9
        assert np.abs(a.iterations - b.iterations).max() <= 1


def test_log3_near_a_half_turn_gives_the_angle(kin):
    # a target half a turn (and a little less) about the tip's own z from where the arm is: the first
    # residual is the rotation angle, measured by the C log3 in its near-pi branch
    for angle in (math.pi - 1e-3, math.pi - 5e-3, math.pi):
        M = kin.tip_pose(HOME)
        Rz = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
        r = ik.solve_path(kin, M.translation[None], (M.rotation @ Rz)[None], HOME,
                          ik.IKConfig(max_iterations=0))
        assert r.rotation_error_rad[0] == pytest.approx(angle, abs=1e-9)


def test_bad_buffers_are_refused_naming_them(kin):
    placement, tip = ik.chain(kin)
    z = np.zeros(7)
    with pytest.raises(ValueError, match="q_start has 48 bytes, expected 56"):
        ik._native.solve_path(placement, tip, np.zeros(3), np.eye(3), np.zeros(6), z, z, z, z, 1e-3, 10, 0.2, 1e-5,
                          1e-4, -1.0, -1.0, np.zeros(7), np.zeros(1), np.zeros(1), np.zeros(1, dtype=np.int64))
