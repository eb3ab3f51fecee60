"""The planner without Zenoh: placement, approach, IK residuals, speed limits, timing, refusals."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import curvvae
from curvvae import artifact
from curvvae.robot import GEN3_LIMITS, HOME_Q_RAD
from curvvae.robot.kinematics import Kinematics
from services.planner.core import REACH_CODES, PlanError, Planner, PlannerConfig
from services.planner.placement import descent, place, quat_wxyz_to_matrix, transfer, unwrap

MODEL = Path(curvvae.__file__).parent / "default_models" / "curvvae"
V_MAX = np.array(GEN3_LIMITS.velocity_rad_s)


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


@pytest.fixture(scope="module")
def learned():
    m = artifact.load(MODEL)
    return {z: m.decode(np.array([z]), 64)[0] for z in [(0.0, -1.2, 0.1), (0.0, -2.3, -1.5), (0.0, -3.4, -3.1)]}


T64 = np.linspace(0.0, 6.4, 64)
HOME = np.array(HOME_Q_RAD)


@pytest.mark.parametrize("z", [(0.0, -1.2, 0.1), (0.0, -2.3, -1.5), (0.0, -3.4, -3.1)])
def test_learned_trajectories_plan_within_residual_speed_and_limit_checks(kin, learned, z):
    plan = Planner(kin).plan(learned[z], T64, HOME)
    r = plan.report
    assert r.position_error_m.max() <= 1e-4 and r.rotation_error_rad.max() <= math.radians(0.05)
    # every waypoint really puts the fork tip on its target
    for i in range(0, len(plan.q_rad), 7):
        M = kin.tip_pose(plan.q_rad[i])
        assert np.linalg.norm(M.translation - plan.tip_position_m[i]) <= 1e-3
    prev = np.vstack([HOME, plan.q_rad[:-1]])
    seg = np.diff(np.r_[0.0, plan.time_to_goal_s])
    assert (np.abs(plan.q_rad - prev) / seg[:, None] <= V_MAX).all()
    assert r.peak_joint_speed_rad_s <= V_MAX.max() and r.min_limit_margin_rad >= 0.02
    assert r.duration_s == pytest.approx(plan.time_to_goal_s[-1])
    # the learned part lasts as requested (the limits allow it at 6.4 s); the approach is as fast as allowed
    assert r.requested_met and r.requested_duration_s == pytest.approx(6.4)
    assert r.learned_duration_s == pytest.approx(6.4, rel=0.02)
    assert r.learned_duration_s == pytest.approx(plan.time_to_goal_s[-1] - plan.time_to_goal_s[r.n_approach])
    assert r.approach_duration_s + r.learned_duration_s == pytest.approx(r.duration_s)
    # the timed trajectory passes every waypoint at its time
    q = plan.trajectory.sample(np.r_[0.0, plan.time_to_goal_s])[0]
    assert np.abs(q - np.vstack([HOME, plan.q_rad])).max() <= 1e-6


def test_the_learned_motion_is_placed_at_the_food_in_the_base_frame(learned):
    poses = learned[(0.0, -1.2, 0.1)]
    p, R = place(poses, (0.5, 0.1, 0.02), math.pi / 2)
    c, s = 0.0, 1.0
    x, y, zc = poses[0, :3]
    assert np.allclose(p[0], [0.5 + c * x - s * y, 0.1 + s * x + c * y, 0.02 + zc])
    assert np.allclose(R[0], pin.rpy.rpyToMatrix(0, 0, math.pi / 2) @ quat_wxyz_to_matrix(poses[0, 3:7]))
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)


def test_the_approach_comes_down_onto_the_start_from_above(kin, learned):
    plan = Planner(kin).plan(learned[(0.0, -1.2, 0.1)], T64, HOME)
    n = plan.report.n_approach
    start = plan.tip_position_m[n]
    # the descent (8 cm, straight down over the start; waypoints at least 0.1 s apart are sent)
    above = plan.tip_position_m[:n, 2] <= start[2] + 0.08 + 1e-3
    over = np.flatnonzero((np.linalg.norm(plan.tip_position_m[:n, :2] - start[:2], axis=1) <= 1e-3) & above)
    assert len(over) >= 1 and (over == np.arange(n - len(over), n)).all()
    down = plan.tip_position_m[over]
    assert (np.diff(down[:, 2]) < 0).all() and down[-1, 2] > start[2]
    # the transfer before it stays above the start's height plus the clearance
    assert plan.tip_position_m[:over[0], 2].min() >= plan.tip_position_m[n:, 2].min() + 0.03 - 1e-9
    # the controller gets its waypoints at least min_segment_s apart (the learned start and the end always)
    gaps = np.diff(np.r_[0.0, plan.time_to_goal_s])
    assert (np.delete(gaps[:n], [n - 1]) >= PlannerConfig().min_approach_segment_s - 1e-9).all()
    assert (gaps[n + 1:] >= PlannerConfig().min_segment_s - 1e-9).all()


def test_descent_transfer_and_unwrap_building_blocks():
    R = np.eye(3)
    p, Rs = descent(np.array([0.5, 0.0, 0.02]), R, height_m=0.08, step_m=0.01)
    assert p.shape == (8, 3) and p[0, 2] == pytest.approx(0.10) and p[-1, 2] == pytest.approx(0.03)
    assert descent(np.zeros(3), R, height_m=0.0, step_m=0.01)[0].shape == (0, 3)
    q = transfer(np.zeros(7), np.full(7, 0.23), 0.05)
    assert q.shape == (4, 7) and np.allclose(q[-1], 0.23 * 4 / 5)  # q_to belongs to what follows
    assert np.abs(np.diff(np.vstack([np.zeros(7), q, np.full(7, 0.23)]), axis=0)).max() <= 0.05
    assert transfer(np.zeros(7), np.full(7, 0.01), 0.05).shape == (0, 7)
    lo = np.array(GEN3_LIMITS.position_lo_rad)
    w = unwrap(np.array([6.0, 1.0, -6.0, 0.0, 3.5, 0.0, 0.0]), np.zeros(7), lo)
    assert np.allclose(w[[0, 2, 4]], [6.0 - 2 * math.pi, -6.0 + 2 * math.pi, 3.5 - 2 * math.pi])
    assert w[1] == 1.0  # limited joints never move by turns


def test_a_request_the_limits_cannot_meet_gets_the_fastest_plan_and_fastest_ignores_the_request(kin, learned):
    planner = Planner(kin)
    poses = learned[(0.0, -3.4, -3.1)]
    fastest = planner.plan(poses, T64, HOME, fastest=True)
    assert fastest.report.requested_duration_s is None and not fastest.report.requested_met
    assert fastest.report.summary()["timing"] == "fastest"
    assert planner.plan(poses, T64 * 5, HOME, fastest=True).report.duration_s == fastest.report.duration_s
    rushed = planner.plan(poses, T64 / 10, HOME)  # 0.64 s: ten times too fast for the arm
    assert not rushed.report.requested_met and rushed.report.learned_duration_s > 0.64 * 1.02
    assert fastest.report.duration_s <= rushed.report.duration_s <= fastest.report.duration_s * 1.01
    slow = planner.plan(poses, T64, HOME)
    assert slow.report.duration_s > rushed.report.duration_s
    for plan in (fastest, rushed, slow):  # the controller's linear moves stay under the velocity limits
        prev = np.vstack([HOME, plan.q_rad[:-1]])
        seg = np.diff(np.r_[0.0, plan.time_to_goal_s])
        assert (np.abs(plan.q_rad - prev) / seg[:, None] <= V_MAX * 0.9 * (1 + 1e-9)).all()


def test_an_unreachable_placement_is_refused_naming_the_waypoint_and_the_headings_tried(kin, learned):
    # beyond the arm's reach, at the preferred heading and the one opposite
    planner = Planner(kin, PlannerConfig(food_xyz_m=(1.6, 0.0, 0.02), food_yaw_offsets_rad=(0.0, math.pi)))
    with pytest.raises(PlanError, match=r"waypoint \d+ .*: the fork tip stays .* mm .* out of reach \(and at no "
                                        r"other heading of the demonstrations' frame about the food: 1 screened") as e:
        planner.plan(learned[(0.0, -1.2, 0.1)], T64, HOME)
    assert e.value.code == "ik_residual" and e.value.details["value_m"] > 1e-3
    assert e.value.details["headings_tried"] == 1  # the other heading failed its screen: no second full plan


def test_a_motion_that_does_not_fit_at_the_preferred_heading_is_planned_at_another_and_says_which(kin):
    m = artifact.load(MODEL)
    poses = m.decode(np.array([m.meta["tilt_latents"]["60"]]), 64)[0]
    at60 = PlannerConfig(food_yaw_rad=math.radians(60.0), food_yaw_offsets_rad=(0.0,))
    with pytest.raises(PlanError) as e:  # the wrist cannot follow the 60 deg strategy turned this way
        Planner(kin, at60).plan(poses, T64, HOME)
    assert e.value.code in REACH_CODES
    plan = Planner(kin, dataclasses.replace(at60, food_yaw_offsets_rad=(0.0, math.radians(90.0)))).plan(
        poses, T64, HOME)
    assert plan.report.food_yaw_deg == pytest.approx(150.0) and plan.report.headings_tried == 2
    assert plan.report.summary()["food_yaw_deg"] == plan.report.food_yaw_deg
    # the learned waypoints are the motion turned to that heading about the food
    p, R = place(poses, at60.food_xyz_m, math.radians(150.0))
    n = plan.report.n_approach
    assert np.allclose(plan.tip_position_m[n:], p) and np.allclose(plan.tip_rotation[n:], R)
    assert plan.report.position_error_m.max() <= 1e-3


def test_an_arm_outside_its_limits_is_refused_naming_the_joint(kin, learned):
    q = HOME.copy()
    q[3] = -2.7  # joint_4's limit is -2.66
    with pytest.raises(PlanError, match=r"the arm's current pose, joint_4: -2.7000 rad .* limit -2.6600") as e:
        Planner(kin).plan(learned[(0.0, -1.2, 0.1)], T64, q)
    assert e.value.details["joint"] == "joint_4"


def test_a_plan_that_would_need_a_joint_past_its_margin_is_refused(kin, learned):
    tight = PlannerConfig(min_limit_margin_rad=2.0)  # no pose of this arm keeps 2 rad of room everywhere
    with pytest.raises(PlanError, match=r"waypoint \d+ .*, joint_\d: .* within 2 rad of its limit") as e:
        Planner(kin, tight).plan(learned[(0.0, -1.2, 0.1)], T64, HOME)
    assert e.value.code == "joint_limit"


def test_malformed_poses_are_refused(kin):
    with pytest.raises(PlanError, match="expected"):
        Planner(kin).plan(np.zeros((5, 6)), np.arange(5.0), HOME)


def test_ik_warm_start_keeps_consecutive_waypoints_on_one_branch(kin, learned):
    plan = Planner(kin).plan(learned[(0.0, -2.3, -1.5)], T64, HOME)
    q = plan.q_rad[plan.report.n_approach:]
    assert np.abs(np.diff(q, axis=0)).max() < 0.1  # no branch flips between neighbouring learned waypoints


def test_plans_are_deterministic(kin, learned):
    a = Planner(kin).plan(learned[(0.0, -1.2, 0.1)], T64, HOME)
    b = Planner(kin).plan(learned[(0.0, -1.2, 0.1)], T64, HOME)
    assert np.array_equal(a.q_rad, b.q_rad) and np.array_equal(a.time_to_goal_s, b.time_to_goal_s)


def test_the_shipped_tilt_latents_of_every_default_model_plan_at_the_preferred_heading(kin):
    for name in ("curvvae", "betavae", "pca", "banana-authors"):
        m = artifact.load(MODEL.parent / name)
        for tilt, z in m.meta["tilt_latents"].items():
            plan = Planner(kin).plan(m.decode(np.array([z]), 64)[0], T64, HOME)
            assert plan.report.position_error_m.max() <= 1e-3, (name, tilt)
            assert plan.report.headings_tried == 1, (name, tilt)


def test_a_plan_from_where_the_last_one_ended_lifts_off_the_plate_first(kin, learned):
    """After a motion the fork rests low at the plate; the next plan must rise straight up before the transfer."""
    planner = Planner(kin)
    first = planner.plan(learned[(0.0, -1.2, 0.1)], T64, HOME)
    q_end = first.q_rad[-1]
    z_end = kin.tip_pose(q_end).translation[2]
    second = planner.plan(learned[(0.0, -3.4, -3.1)], T64, q_end)
    z = second.tip_position_m[:, 2]
    xy = second.tip_position_m[:, :2]
    rising = np.flatnonzero(np.abs(xy - kin.tip_pose(q_end).translation[:2]).max(axis=1) < 1e-6)
    assert len(rising) >= 3 and (np.diff(z[rising]) > 0).all() and z[rising[0]] > z_end
    n = second.report.n_approach
    assert z[:n].min() >= min(z_end, z[n]) - 1e-6  # never below where it started or where it is going


def test_a_plan_made_while_the_arm_moves_leaves_it_time_to_reach_the_first_waypoint(kin, learned):
    from services.rt_controller.interpolation import PreparedTrajectory
    from services.rt_controller.safety import check_start

    planner = Planner(kin)
    plan = planner.plan(learned[(0.0, -1.2, 0.1)], T64, HOME)
    assert planner.allow_for_motion(plan, HOME, np.zeros(7), 0.2) is plan  # at rest: nothing to allow for
    assert planner.allow_for_motion(plan, HOME, np.full(7, 0.005), 2.0) is plan  # a held pose's speeds are noise
    dq = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.7, 0.7])  # the wrist turning fast, 0.2 s before the controller takes it
    later = planner.allow_for_motion(plan, HOME, dq, 0.2)
    q_then = HOME + dq * 0.2
    assert check_start(PreparedTrajectory("t", plan.q_rad, plan.time_to_goal_s), q_then, GEN3_LIMITS) is not None
    assert check_start(PreparedTrajectory("t", later.q_rad, later.time_to_goal_s), q_then, GEN3_LIMITS) is None
    delay = later.start_delay_s
    assert delay > 0 and np.allclose(later.time_to_goal_s, plan.time_to_goal_s + delay)
    assert later.report.duration_s == pytest.approx(plan.report.duration_s + delay)
    assert later.report.learned_duration_s == plan.report.learned_duration_s
