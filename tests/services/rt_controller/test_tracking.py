"""Closed loop in lockstep: the controller's tick code driving the pybullet Gen3 (tests/.../rig.py).

Scenario: the arm rests at HOME_Q_RAD; the controller holds it, then gets the
issue's test trajectory (64 waypoints, every joint through ±0.3 rad, 6.4 s) as
JointTrajectory bytes, exactly as the service would. Errors are measured
against the planned path (piecewise linear through the waypoints at their
times), not against the controller's own reference.
"""

from __future__ import annotations

import numpy as np
import pytest

from curvvae.robot.gen3 import GEN3_LIMITS
from curvvae_proto.messages import RobotEffort
from services.rt_controller.core import FAULT, HOLD, TRACKING
from services.rt_controller.inputs import Refusal
from services.sim_robot.arm import SimArm

from .rig import HOME, LockstepRig, desired, sine_trajectory

LIMIT = np.array(GEN3_LIMITS.effort_nm)


@pytest.fixture(scope="module")
def tracked():
    """One 6.4 s run shared by the accuracy checks (about a second of CPU)."""
    with LockstepRig() as rig:
        rig.run(0.1)
        traj = sine_trajectory()
        assert not isinstance(rig.send(traj), Refusal)
        t0 = rig.t_s
        rig.run(6.6)
        yield rig, traj, t0


def test_tracks_the_64_waypoint_trajectory_within_a_hundredth_of_a_radian_rms(tracked):
    rig, traj, t0 = tracked
    r = rig.record.arrays()
    during = (r["t_s"] >= t0) & (r["t_s"] < t0 + traj.time_to_goal_s[-1])
    error = r["q_rad"][during] - desired(traj, HOME, r["t_s"][during] - t0)  # (ticks, 7)
    rms = np.sqrt((error**2).mean(axis=0))
    worst = np.abs(error).max(axis=0)
    print(f"tracking error per joint: rms {np.round(rms * 1e3, 2)} mrad, max {np.round(worst * 1e3, 2)} mrad")
    assert np.all(rms <= 0.01) and np.all(worst <= 0.03)
    assert np.all(rms <= 0.002)  # the goal with margin, so a slower machine or a stiffer sim still passes
    assert {m for m in r["mode"][during]} == {TRACKING}


def test_ends_holding_the_last_waypoint_with_every_effort_within_its_limit(tracked):
    rig, traj, _ = tracked
    r = rig.record.arrays()
    assert rig.core.mode == HOLD and rig.core.reason_code == "trajectory_done"
    assert np.abs(rig.arm.state().q_rad - traj.q_rad[-1]).max() < 0.005
    assert np.all(np.abs(r["tau_nm"]) <= LIMIT)
    assert rig.arm.saturations.sum() == 0  # the sim never had to clip what it was sent


def test_a_trajectory_replaced_midway_continues_from_where_the_arm_is_without_a_jump():
    with LockstepRig() as rig:
        rig.run(0.1)
        rig.send(sine_trajectory())
        rig.run(2.0)
        k_switch = len(rig.record.t_s)
        q_at_switch = rig.arm.state().q_rad
        # the replacement heads the other way (opposite signs) from the current pose
        replacement = sine_trajectory(amplitude_rad=0.15, duration_s=3.2, n=32, signs=(-1, 1, -1, 1, -1, 1, -1),
                                      start=q_at_switch, trajectory_id="replacement")
        assert not isinstance(rig.send(replacement), Refusal)
        rig.run(3.4)
        r = rig.record.arrays()
    assert rig.core.trajectory_id == "replacement" and rig.core.mode == HOLD
    # the reference starts at the measured angles: no position jump
    np.testing.assert_allclose(r["q_cmd_rad"][k_switch], r["q_rad"][k_switch], atol=1e-12)
    # the effort at the switch moves about as much as at an ordinary waypoint, although the reference slope
    # reverses here (~0.4 rad/s against a few hundredths at waypoints): no step of Kp·M·lag, no unfiltered
    # Kd·M·Δv (which would be ~40 N·m)
    dtau = np.abs(np.diff(r["tau_nm"], axis=0))  # (ticks - 1, 7)
    at_switch = dtau[k_switch - 1: k_switch + 2].max(axis=0)
    while_tracking = dtau[100:k_switch - 1].max(axis=0)
    print(f"|Δtau| at the switch {np.round(at_switch, 2)} N·m, largest before {np.round(while_tracking, 2)}")
    assert np.all(at_switch <= 2.0 * while_tracking + 0.05)
    assert at_switch.max() < 3.0
    # and the replacement is tracked as well as any trajectory
    t0 = r["t_s"][k_switch]
    during = (r["t_s"] >= t0) & (r["t_s"] <= t0 + 3.2)
    error = r["q_rad"][during] - desired(replacement, q_at_switch, r["t_s"][during] - t0)
    assert np.sqrt((error**2).mean(axis=0)).max() <= 0.01 and np.abs(error).max() <= 0.03


def test_a_lost_sim_faults_into_a_safe_hold_and_a_restarted_one_is_held_where_it_stands():
    """The sim process dies mid-trajectory (no more states) and comes back as a fresh process: a new arm
    at the same pose, its seq and simulated clock starting again at 0."""
    with LockstepRig() as rig:
        rig.run(0.1)
        rig.send(sine_trajectory())
        rig.run(1.0)
        q_last = rig.record.q_rad[-1]  # the last state the controller saw
        timeout = rig.settings.lockstep_stale_timeout_s
        published = []
        wall = rig.wall_s
        while wall < rig.wall_s + timeout + 0.1:  # the adapter keeps polling: nothing arrives
            wall += 0.001
            out = rig.loop.step(wall, None)
            if out is not None:
                published.append(RobotEffort.decode(out))
        assert rig.core.mode == FAULT and rig.core.reason_code == "stale_state"
        assert len(published) == 1  # exactly one safe-hold effort: gravity at the last known pose
        rig.core.dynamics.update(q_last)
        np.testing.assert_allclose(published[0].tau_nm, np.clip(rig.core.dynamics.gravity_nm, -LIMIT, LIMIT))
        q_now = rig.arm.state().q_rad
        rig.arm.close()
        rig.arm = SimArm(q0_rad=q_now)  # the restarted sim, standing where the old one stopped
        rig.seq = 0
        rig.wall_s = wall
        rig.tick()
        assert rig.core.mode == HOLD and rig.core.reason_code == "state_restored"
        np.testing.assert_allclose(rig.core.q_ref_rad, q_now, atol=1e-9)
        rig.run(1.0)
        drift = np.abs(rig.arm.state().q_rad - q_now).max()
        assert drift < 1e-3, f"the held arm moved {drift} rad"
        assert rig.core.mode == HOLD
