"""The controller's state machine, fed measured states directly (no physics): modes, refusals, faults.

Each test builds the service's own core (`main.build_loop`, default settings,
Pinocchio dynamics) and plays the robot by hand: a pose, a velocity, an age.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from curvvae.robot.gen3 import GEN3_LIMITS, HOME_Q_RAD
from services.rt_controller.config import RtControllerSettings
from services.rt_controller.core import FAULT, HOLD, IDLE, TRACKING, Controller
from services.rt_controller.dynamics import ArmDynamics
from services.rt_controller.interpolation import PreparedTrajectory
from services.rt_controller.main import build_loop

HOME = np.array(HOME_Q_RAD)
DT = 0.002
LIMIT = np.array(GEN3_LIMITS.effort_nm)
Z = np.zeros(7)


def _core(**settings) -> Controller:
    loop, _ = build_loop(RtControllerSettings(**settings))
    return loop.core


def _gravity(q) -> np.ndarray:
    dyn = ArmDynamics()
    dyn.update(np.asarray(q, float))
    return dyn.gravity_nm.copy()


def _codes(core) -> list[str]:
    out = [e[1] for e in core.events]
    core.events.clear()
    return out


def _ramp(delta=0.2, n=10, dt=0.1, start=HOME, name="ramp") -> PreparedTrajectory:
    t = np.arange(1, n + 1) * dt
    q = start[None, :] + np.linspace(0, 1, n + 1)[1:, None] * delta
    return PreparedTrajectory(name, q, t)


def _track(core, t, q=None, dq=Z, age=0.0):
    """One tick with the arm at `q` (default: exactly on the previous reference)."""
    core.observe(core.q_ref_rad.copy() if q is None else np.asarray(q, float), np.asarray(dq, float))
    core.tick(t, age)
    return core.tau_nm.copy()


def test_publishes_nothing_before_the_first_state_then_holds_the_start_pose_in_idle():
    core = _core()
    assert core.tick(0.0, math.inf) is False and core.mode == IDLE and core.reason_code == "waiting_for_state"
    core.observe(HOME, Z)
    assert core.tick(DT, 0.0) is True
    assert core.mode == IDLE and core.reason_code == "holding_start_pose"
    np.testing.assert_allclose(core.q_ref_rad, HOME)
    np.testing.assert_allclose(core.tau_nm, _gravity(HOME), atol=1e-9)  # at rest on its reference: gravity only


def test_a_trajectory_is_tracked_and_then_held_at_its_last_waypoint():
    core = _core()
    _track(core, 0.0, HOME)
    traj = _ramp()
    core.offer(traj)
    _track(core, DT)
    assert core.mode == TRACKING and core.trajectory_id == "ramp" and "tracking" in _codes(core)
    t = DT
    while core.mode == TRACKING and t < 5.0:
        t += DT
        tau = _track(core, t)
        assert np.all(np.abs(tau) <= LIMIT)
    assert core.mode == HOLD and core.reason_code == "trajectory_done" and core.progress == 1.0
    np.testing.assert_allclose(core.q_ref_rad, traj.q_rad[-1])
    assert t == pytest.approx(DT + traj.duration_s, abs=DT)
    assert _codes(core) == ["trajectory_done"]


def test_a_new_trajectory_while_tracking_starts_from_the_measured_angles_without_a_jump():
    """At the switch the reference is the measured pose and the effort differs from what the old trajectory
    would have commanded only by the new slope's velocity feed-forward: the lag's P action carries over."""
    a, b = _core(), _core()  # b: the same controller without the preemption
    for core in (a, b):
        _track(core, 0.0, HOME)
        core.offer(_ramp(delta=0.3, n=30))
        t = 0.0
        for _ in range(200):
            t += DT
            _track(core, t, core.q_ref_rad - 0.003, dq=core.dq_ref_rad_s)  # moving, 3 mrad behind
    replacement = _ramp(delta=-0.2, n=20, start=a.q_rad, name="replacement")
    a.offer(replacement)
    q, dq = a.q_ref_rad - 0.003, a.dq_ref_rad_s.copy()
    tau_a, tau_b = _track(a, t + DT, q, dq), _track(b, t + DT, q, dq)
    assert not a.pid.saturated.any() and not b.pid.saturated.any()
    assert a.mode == TRACKING and a.trajectory_id == "replacement"
    np.testing.assert_allclose(a.q_ref_rad, q, atol=1e-12)  # starts at the measured angles
    g = a.pid.gains
    M = b.dynamics.inertia
    np.testing.assert_allclose(tau_a - tau_b, M @ (g.kd * g.velocity_feedforward * (a.pid.dq_ff - b.pid.dq_ff)),
                               atol=1e-9)  # the new slope enters through the feed-forward's low-pass ...
    unfiltered = M @ (g.kd * g.velocity_feedforward * (a.dq_ref_rad_s - b.dq_ref_rad_s))  # ~20 N·m here
    assert np.abs(tau_a - tau_b).max() < 0.15 * np.abs(unfiltered).max()  # ... so it is gentle
    # without the hand-over, the lag's P action (Kp·M·3 mrad) would have stepped away
    assert np.abs(M @ (g.kp * np.full(7, 0.003))).max() > 5.0
    assert any("replacing 'ramp' from the current pose" in e[2] for e in a.events)


def test_a_trajectory_too_fast_from_the_current_pose_is_refused_and_the_motion_goes_on():
    core = _core()
    _track(core, 0.0, HOME)
    core.offer(_ramp())
    _track(core, DT)
    _codes(core)
    far = _ramp(delta=0.5, n=2, dt=0.1, start=HOME + 0.5, name="too_fast")  # 1 rad in 0.1 s from where it is
    ref_before = core.q_ref_rad.copy()
    core.offer(far)
    _track(core, 2 * DT)
    assert core.mode == TRACKING and core.trajectory_id == "ramp"
    assert np.abs(core.q_ref_rad - ref_before).max() < 0.01  # still the old ramp's reference
    level, code, message, details = core.events.popleft()
    assert (level, code) == ("warning", "refused_start_velocity")
    assert "'too_fast' refused: waypoint 0 (from the current position) joint_1 speed" in message
    assert details["waypoint"] == 0 and details["joint"] == "joint_1" and details["limit"] == 0.8727
    assert details["value"] == pytest.approx(7.5)  # 0.75 rad to waypoint 0 in 0.1 s


def test_a_hold_request_stops_at_the_measured_pose():
    core = _core()
    _track(core, 0.0, HOME)
    core.offer(_ramp())
    t = 0.0
    for _ in range(100):
        t += DT
        _track(core, t)
    core.request_hold("operator stop")
    q = core.q_ref_rad - 0.001
    _track(core, t + DT, q)
    assert core.mode == HOLD and core.reason_code == "hold_requested" and core.reason == "operator stop"
    np.testing.assert_allclose(core.q_ref_rad, q)


def test_stale_state_faults_within_one_more_tick_into_a_gravity_only_safe_hold_and_recovers_to_hold():
    core = _core()
    _track(core, 0.0, HOME)
    core.offer(_ramp())
    t = 0.0
    for _ in range(50):
        t += DT
        _track(core, t)
    _codes(core)
    q_last = core.q_rad.copy()
    timeout = core.config.stale_timeout_s
    age = 0.0
    while age + DT < timeout:  # no new state: ages 2, 4, 6, 8 ms are tolerated
        age += DT
        core.tick(t + age, age)
        assert core.mode == TRACKING
    core.tick(t + timeout, timeout)  # the next tick after the timeout: FAULT
    assert core.mode == FAULT and core.fault_kind == "stale" and core.reason_code == "stale_state"
    assert "no robot state for 10.0 ms (timeout 10.0 ms)" in core.reason
    np.testing.assert_allclose(core.tau_nm, np.clip(_gravity(q_last), -LIMIT, LIMIT), atol=1e-9)
    assert core.stale_faults == 1 and _codes(core) == ["stale_state"]
    fault_tau = core.tau_nm.copy()
    # trajectories are refused while blind
    core.offer(_ramp(name="blind"))
    core.tick(t + 0.02, 0.02)
    assert core.mode == FAULT and _codes(core) == ["refused_in_fault"]
    # the state comes back (the arm sagged a little meanwhile): HOLD where it is now, no jump
    q_now = q_last + 0.002
    tau = _track(core, t + 0.03, q_now, age=0.0)
    assert core.mode == HOLD and core.reason_code == "state_restored" and _codes(core) == ["state_restored"]
    np.testing.assert_allclose(core.q_ref_rad, q_now)
    np.testing.assert_allclose(tau, _gravity(q_now), atol=1e-9)  # P = I = D = 0 at rest on the new hold pose
    assert np.abs(tau - fault_tau).max() < 0.2
    assert core.stale_faults == 1


def test_an_implausible_measured_state_faults_holds_where_it_is_and_clears_when_plausible():
    core = _core()
    _track(core, 0.0, HOME)
    _codes(core)
    q = HOME.copy()
    q[1] = 2.48  # joint_2 beyond 2.41 + 0.05
    _track(core, DT, q)
    assert core.mode == FAULT and core.fault_kind == "state" and core.reason_code == "state_position"
    level, code, message, details = core.events.popleft()
    assert level == "error" and details["joint"] == "joint_2" and details["value"] == 2.48
    np.testing.assert_allclose(core.q_ref_rad, q)
    core.offer(_ramp(start=q))
    _track(core, 2 * DT, q)
    assert core.mode == FAULT and _codes(core) == ["refused_in_fault"]
    _track(core, 3 * DT, HOME, dq=np.full(7, 2.5))  # back inside the limits, but moving far too fast
    assert core.mode == FAULT  # one fault at a time: still FAULT
    _track(core, 4 * DT, HOME)
    assert core.mode == HOLD and core.reason_code == "state_plausible"


def test_a_joint_far_from_its_reference_aborts_the_trajectory_and_holds():
    core = _core()
    _track(core, 0.0, HOME)
    core.offer(_ramp())
    _track(core, DT)
    q = core.q_ref_rad.copy()
    q[4] -= 0.25  # joint_5 blocked 0.25 rad away (tolerance 0.2)
    _track(core, 2 * DT, q)
    assert core.mode == HOLD and core.reason_code == "path_tolerance"
    assert "joint_5 is 0.25" in core.reason and "'ramp' aborted" in core.reason
    np.testing.assert_allclose(core.q_ref_rad, q)


def test_a_trajectory_before_any_state_is_refused():
    core = _core()
    core.offer(_ramp())
    assert core.tick(0.0, math.inf) is False
    assert _codes(core) == ["refused_no_state"] and core.mode == IDLE
