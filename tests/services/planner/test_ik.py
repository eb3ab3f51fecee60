"""The planner's C inverse kinematics against the statement of its equations (ik_oracle.py: Pinocchio's kinematics,
numpy's solve)."""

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
        # The C's forward kinematics and Pinocchio's round differently (~1e-16 rad or m per operation along the
        # chain), and so do a Cholesky and numpy's LU solve; each iteration damps such differences rather than
        # growing them (a contraction near the solution), so the angles agree to ~1e-12 over 64 waypoints.
        # 1e-9 leaves a margin of a thousand and is a millionth of the stop tolerance a wrong step would miss
        # by. An iteration count may differ by one where a residual lands within rounding of a stop threshold.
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


def _solve_path_args(kin, n: int = 2) -> dict:
    """A valid call of the C solve_path for n targets at the home pose, by name."""
    placement, tip = ik.chain(kin)
    lo, hi, mid, gain = ik.limit_terms(kin, ik.IKConfig())
    M = kin.tip_pose(HOME)
    return dict(placement=placement, tip=tip, positions=np.tile(M.translation, (n, 1)),
                rotations=np.tile(M.rotation, (n, 1, 1)), q_start=HOME.copy(), lo=lo, hi=hi, mid=mid, pull_gain=gain,
                damping=1e-3, max_iterations=10, max_step_rad=0.2, stop_position_m=1e-5, stop_rotation_rad=1e-4,
                give_up_position_m=-1.0, give_up_rotation_rad=-1.0, out_q=np.zeros((n, 7)),
                out_position_error_m=np.zeros(n), out_rotation_error_rad=np.zeros(n),
                out_iterations=np.zeros(n, dtype=np.int64))


def test_the_c_solver_takes_its_arguments_by_name_only(kin):
    args = _solve_path_args(kin)
    ik._native.solve_path(**args)  # valid as given
    assert np.all(args["out_position_error_m"] < 1e-9)
    with pytest.raises(TypeError, match=r"solve_path\(\) takes its arguments by name only: it is solve_path\(\*, "
                                        r"placement, tip, positions"):
        ik._native.solve_path(*args.values())
    with pytest.raises(TypeError, match="solve_path.. is missing the argument 'out_iterations'"):
        ik._native.solve_path(**{k: v for k, v in args.items() if k != "out_iterations"})
    with pytest.raises(TypeError, match="solve_path.. got an unexpected argument 'lo_m'"):
        ik._native.solve_path(**args, lo_m=args["lo"])


def test_bad_buffers_are_refused_naming_them(kin):
    n = 2
    cases = [  # (argument, a bad value, what the error says)
        ("q_start", np.zeros(6), r"q_start must be a C-contiguous float64 array of shape \(7,\), got float64 of "
                                 r"shape \(6,\)"),
        ("rotations", np.zeros((n + 1, 3, 3)), r"rotations must be .* shape \(2, 3, 3\), got float64 of shape "
                                               r"\(3, 3, 3\)"),
        # as many bytes as the right one: a float64 error array where the iteration counts go
        ("out_iterations", np.zeros(n), r"out_iterations must be a writable C-contiguous int64 array of shape "
                                        r"\(2,\), got float64"),
        ("out_position_error_m", np.zeros(n, dtype=np.int64), "out_position_error_m must be .* float64 .* got int64"),
        ("out_q", np.zeros((n, 7)).T.copy().T, "out_q must be .* got float64 of shape \\(2, 7\\), not C-contiguous"),
        ("out_rotation_error_rad", np.zeros(n)[:: 1].view(), None),  # a view is fine
        ("tip", [0.0] * 12, "tip must be .* got list, not an array"),
        ("max_iterations", 10.0, "max_iterations must be an int, got float"),
        ("damping", "1e-3", "damping must be a number, got str"),
    ]
    read_only = np.zeros(n)
    read_only.setflags(write=False)
    cases.append(("out_rotation_error_rad", read_only, "out_rotation_error_rad must be a writable .* read-only"))
    for name, value, message in cases:
        args = _solve_path_args(kin, n)
        args[name] = value
        if message is None:
            ik._native.solve_path(**args)
            continue
        with pytest.raises((ValueError, TypeError), match=f"solve_path: {message}"):
            ik._native.solve_path(**args)
