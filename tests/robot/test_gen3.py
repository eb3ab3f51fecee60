"""The Gen3 description: Pinocchio and pybullet read the same URDF and agree on the fork tip."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pybullet
import pytest

from curvvae.robot import GEN3_LIMITS, HOME_Q_RAD, JOINT_NAMES, TIP_FRAME, ForkMount, JointLimits, LimitError, urdf, write_urdf
from curvvae.robot.kinematics import Kinematics, quat_wxyz

# gen3_7dof.md, row by row: (lower, upper) or None for continuous, effort
TABLE = [(None, 39), ((-2.41, 2.41), 39), (None, 39), ((-2.66, 2.66), 39), (None, 9), ((-2.23, 2.23), 9), (None, 9)]


@pytest.fixture(scope="module")
def bullet(tmp_path_factory):
    mount = ForkMount(xyz_m=(0.01, -0.02, 0.17), rpy_rad=(0.1, -0.2, 0.3))  # not the default: offsets must flow
    client = pybullet.connect(pybullet.DIRECT)
    try:
        path = write_urdf(mount, directory=tmp_path_factory.mktemp("urdf"))
        body = pybullet.loadURDF(str(path), useFixedBase=True, flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                                 physicsClientId=client)
        yield client, body, mount
    finally:
        pybullet.disconnect(client)


def _indices(client, body):
    joints, links = {}, {}
    for j in range(pybullet.getNumJoints(body, physicsClientId=client)):
        info = pybullet.getJointInfo(body, j, physicsClientId=client)
        joints[info[1].decode()] = info
        links[info[12].decode()] = j
    return joints, links


def test_pinocchio_and_pybullet_agree_on_the_fork_tip(bullet):
    client, body, mount = bullet
    joints, links = _indices(client, body)
    kin = Kinematics(mount)
    rng = np.random.default_rng(7)
    lo = np.where(np.isinf(GEN3_LIMITS.position_lo_rad), -math.pi, GEN3_LIMITS.position_lo_rad)
    hi = np.where(np.isinf(GEN3_LIMITS.position_hi_rad), math.pi, GEN3_LIMITS.position_hi_rad)
    for _ in range(200):
        q = rng.uniform(lo, hi)
        for name, qi in zip(JOINT_NAMES, q):
            pybullet.resetJointState(body, joints[name][0], qi, physicsClientId=client)
        state = pybullet.getLinkState(body, links[TIP_FRAME], computeForwardKinematics=True, physicsClientId=client)
        position, quat_xyzw = np.array(state[4]), state[5]
        R_bullet = np.array(pybullet.getMatrixFromQuaternion(quat_xyzw)).reshape(3, 3)
        oMtip = kin.tip_pose(q)
        assert np.abs(position - oMtip.translation).max() <= 1e-6
        assert np.linalg.norm(pin.log3(R_bullet.T @ oMtip.rotation)) <= 1e-6


def test_joint_and_effort_limits_match_the_table(bullet):
    client, body, _ = bullet
    joints, _ = _indices(client, body)
    kin = Kinematics()
    for i, (name, (pos, effort)) in enumerate(zip(JOINT_NAMES, TABLE)):
        info = joints[name]
        assert info[2] == pybullet.JOINT_REVOLUTE
        assert info[10] == pytest.approx(effort) and GEN3_LIMITS.effort_nm[i] == effort
        assert info[11] == pytest.approx(0.8727)
        jid = kin.model.getJointId(name)
        assert kin.model.effortLimit[kin.model.joints[jid].idx_v] == pytest.approx(effort)
        if pos is None:
            assert math.isinf(GEN3_LIMITS.position_lo_rad[i]) and math.isinf(GEN3_LIMITS.position_hi_rad[i])
            assert kin.model.joints[jid].nq == 2  # continuous in Pinocchio too
        else:
            assert (info[8], info[9]) == pytest.approx(pos)
            assert (GEN3_LIMITS.position_lo_rad[i], GEN3_LIMITS.position_hi_rad[i]) == pos
            k = kin.model.joints[jid].idx_q
            assert (kin.model.lowerPositionLimit[k], kin.model.upperPositionLimit[k]) == pytest.approx(pos)


def test_the_arm_straight_up_puts_the_tip_above_the_base():
    oMtip = Kinematics().tip_pose(np.zeros(7))
    # base 0.15643 + 0.12838 + 0.21038*2 + 0.20843 + 0.10593*2 + 0.061525 + grasp 0.14 + fork 0.16
    assert oMtip.translation[2] == pytest.approx(1.48739, abs=1e-4)
    assert np.hypot(*oMtip.translation[:2]) < 0.03


def test_gravity_torque_is_small_upright_and_loads_the_shoulder_when_leaning():
    kin = Kinematics()
    assert np.abs(kin.gravity(np.zeros(7))).max() < 0.01  # only the links' small off-axis COMs
    tau = kin.gravity(np.array([0, 0.8, 0, 0, 0, 0, 0]))
    assert abs(tau[1]) > 10  # most of the arm's ~9 kg hangs off joint 2
    assert np.abs(tau).max() <= 39


def test_jacobian_matches_finite_differences():
    kin = Kinematics()
    q = np.array([0.3, -0.5, 0.2, 1.4, -0.3, 0.8, 0.1])
    oMtip, J = kin.tip_jacobian(q)
    eps = 1e-7
    for j in range(7):
        dq = q.copy()
        dq[j] += eps
        M = kin.tip_pose(dq)
        v = (M.translation - oMtip.translation) / eps
        w = pin.log3(M.rotation @ oMtip.rotation.T) / eps
        assert np.allclose(J[:3, j], v, atol=1e-5) and np.allclose(J[3:, j], w, atol=1e-5)


def test_quat_wxyz_is_unit_with_nonnegative_w():
    R = pin.rpy.rpyToMatrix(0.3, -2.9, 1.0)
    q = quat_wxyz(R)
    assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
    assert np.allclose(pin.Quaternion(q[0], *q[1:]).toRotationMatrix(), R)


@pytest.mark.parametrize("bad, words", [
    (dict(effort_nm=(39.0,) * 6), "effort_nm: expected 7"),
    (dict(velocity_rad_s=(0.87,) * 6 + (-1.0,)), "velocity_rad_s of joint_7"),
    (dict(position_lo_rad=(0.0,) * 7, position_hi_rad=(0.0,) * 7), "position limits of joint_1"),
])
def test_a_bad_limit_table_names_the_joint_and_quantity(bad, words):
    fields = dict(position_lo_rad=GEN3_LIMITS.position_lo_rad, position_hi_rad=GEN3_LIMITS.position_hi_rad,
                  velocity_rad_s=GEN3_LIMITS.velocity_rad_s, acceleration_rad_s2=GEN3_LIMITS.acceleration_rad_s2,
                  effort_nm=GEN3_LIMITS.effort_nm) | bad
    with pytest.raises(LimitError, match=words):
        JointLimits(**fields)


def test_a_bad_fork_mount_is_refused():
    with pytest.raises(LimitError, match="ForkMount.xyz_m"):
        ForkMount(xyz_m=(0.0, 0.0, float("nan")))
    assert 'name="fork_tip"' in urdf(ForkMount())


def test_home_puts_the_prongs_down_in_front_of_the_base():
    oMtip = Kinematics().tip_pose(np.array(HOME_Q_RAD))
    assert np.allclose(oMtip.translation, [0.5, 0.0, 0.25], atol=0.01)
    assert oMtip.rotation[:, 2] @ np.array([0, 0, -1.0]) > math.cos(math.radians(1))
    lo, hi = np.array(GEN3_LIMITS.position_lo_rad), np.array(GEN3_LIMITS.position_hi_rad)
    assert np.all((np.array(HOME_Q_RAD) > lo + 0.3) & (np.array(HOME_Q_RAD) < hi - 0.3))
