"""Properties of the controller's tick (the C, through kernel.py, pid.py, interpolation.py, safety.py), over
inputs hypothesis draws: efforts never beyond a joint's limit, references never beyond the position limits
or faster than the speed limit for an accepted trajectory, the state check flagging exactly the implausible
states, efforts continuous across waypoint crossings, and the PID settling on a held setpoint against an
unmodelled constant torque."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from curvvae.robot.gen3 import GEN3_LIMITS
from services.rt_controller.interpolation import PreparedTrajectory, WaypointFollower
from services.rt_controller.kernel import NJ, Kernel
from services.rt_controller.pid import JointPid, PidGains
from services.rt_controller.safety import StateCheck, check_start, check_trajectory

LIMIT = np.array(GEN3_LIMITS.effort_nm)
LO, HI = GEN3_LIMITS.arrays()["position_lo_rad"], GEN3_LIMITS.arrays()["position_hi_rad"]
VMAX = np.array(GEN3_LIMITS.velocity_rad_s)
BOUNDED = np.isfinite(LO)
PROPERTY = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _inertia(rng: np.random.Generator) -> np.ndarray:
    """A random symmetric positive definite 7x7 inertia, eigenvalues in [0.05, 2] kg·m²."""
    Q, _ = np.linalg.qr(rng.normal(size=(NJ, NJ)))
    return Q @ np.diag(rng.uniform(0.05, 2.0, NJ)) @ Q.T


def _controller(bandwidth: float = 25.0, **options) -> tuple[Kernel, JointPid, WaypointFollower]:
    k = Kernel()
    gains = PidGains.from_bandwidth(np.full(NJ, bandwidth), np.full(NJ, 50.0), LIMIT, **options)
    return k, JointPid(gains, k), WaypointFollower(k)


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), bandwidth=st.floats(1.0, 60.0), scale=st.sampled_from([0.01, 0.3, 3.0]))
def test_no_effort_ever_exceeds_its_joints_limit(seed, bandwidth, scale):
    rng = np.random.default_rng(seed)
    k, pid, follower = _controller(bandwidth, handover_s=0.05, feedforward_filter_s=0.02)
    M, g = _inertia(rng), rng.normal(0.0, 20.0, NJ)
    follower.hold(rng.uniform(-1.0, 1.0, NJ))
    for tick in range(20):
        k.q[:], k.dq[:] = rng.normal(0.0, scale, NJ), rng.normal(0.0, 3 * scale, NJ)
        follower.sample(0.002 * tick)
        assert pid.update(dt_s=0.002, g=g, M=M)
        assert np.all(np.abs(k.tau) <= LIMIT)
        np.testing.assert_array_equal(k.tau, np.clip(k.raw, -LIMIT, LIMIT))  # what is applied is the law, clipped
        assert np.all(np.abs(k.integral) <= 50.0)


@PROPERTY
@given(q=st.lists(st.floats(-4.0, 4.0), min_size=NJ, max_size=NJ),
       dq=st.lists(st.floats(-3.0, 3.0), min_size=NJ, max_size=NJ))
def test_the_state_check_flags_exactly_the_implausible_states(q, dq):
    k = Kernel()
    check = StateCheck(GEN3_LIMITS, position_tolerance_rad=0.05, velocity_fault_rad_s=2 * VMAX[0], kernel=k)
    k.q[:], k.dq[:] = q, dq
    q, dq = np.array(q), np.array(dq)
    outside = (q < LO - 0.05) | (q > HI + 0.05)
    too_fast = np.abs(dq) > 2 * VMAX[0]
    v = check.check()
    if not (outside.any() or too_fast.any()):
        assert v is None
    elif outside.any():
        j = GEN3_LIMITS.names.index(v.joint)
        assert v.code == "state_position" and outside[j] and j == int(np.argmax(outside))
    else:
        j = GEN3_LIMITS.names.index(v.joint)
        assert v.code == "state_velocity" and abs(dq[j]) == np.abs(dq).max()


def _trajectory(rng: np.random.Generator, n: int) -> PreparedTrajectory:
    """Waypoints inside the position limits, spaced in time so that no joint needs more than its speed limit."""
    # near a random pose (a trajectory across the whole range would be tens of seconds of ticks)
    centre = rng.uniform(np.where(BOUNDED, LO, -4.0), np.where(BOUNDED, HI, 4.0))
    q = np.where(BOUNDED, np.clip(centre + rng.uniform(-0.5, 0.5, (n, NJ)), LO, HI),
                 centre + rng.uniform(-0.5, 0.5, (n, NJ)))
    steps = np.abs(np.diff(q, axis=0, prepend=q[:1])) / VMAX  # seconds each joint needs between waypoints
    dt = steps.max(axis=1) * rng.uniform(1.0, 1.5, n) + rng.uniform(0.01, 0.2, n)
    return PreparedTrajectory("p", q, np.cumsum(dt))


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 8), lag=st.floats(0.0, 1.0))
def test_an_accepted_trajectory_keeps_the_reference_inside_the_limits(seed, n, lag):
    """Whatever the arm does inside its limits (here: a fraction `lag` of the way behind its reference), the
    reference stays inside the position limits; an arm that follows it exactly is asked for no speed above
    its limit."""
    rng = np.random.default_rng(seed)
    traj = _trajectory(rng, n)
    q0 = traj.q_rad[0] - rng.uniform(0.0, 1.0) * VMAX * traj.time_to_goal_s[0] * rng.choice([-1, 1], NJ)
    q0 = np.where(BOUNDED, np.clip(q0, LO, HI), q0)
    assert check_trajectory(traj, GEN3_LIMITS) is None and check_start(traj, q0, GEN3_LIMITS) is None
    for arm_lags in (False, True):
        k = Kernel()
        follower = WaypointFollower(k)
        k.q[:] = q0
        follower.start(traj, 0.0)
        for tick in range(int(traj.duration_s / 0.002) + 2):
            follower.sample(0.002 * tick)
            ref = k.q_ref
            assert np.all(ref[BOUNDED] >= LO[BOUNDED] - 1e-12) and np.all(ref[BOUNDED] <= HI[BOUNDED] + 1e-12)
            if not arm_lags:
                assert np.all(np.abs(k.dq_ref) <= VMAX * (1 + 1e-6))
            k.q[:] = ref + lag * (k.q - ref) if arm_lags else ref  # inside the limits: between arm and reference


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), offset=st.floats(0.01, 0.1))
def test_the_effort_does_not_step_when_a_waypoint_re_bases_the_reference(seed, offset):
    """The arm is `offset` away from its reference when waypoint 0's time comes; the reference then jumps onto
    the arm (the paper's rule). With the hand-over and the feed-forward filter (the controller's defaults)
    the effort 0.1 µs before and at that instant is the same to a fraction of a millinewton-metre; the jump
    without them would be Kp·M·offset, tens of N·m."""
    rng = np.random.default_rng(seed)
    k, pid, follower = _controller(handover_s=0.05, feedforward_filter_s=0.02)
    M, g = _inertia(rng), rng.normal(0.0, 5.0, NJ)
    q_goal = rng.uniform(-1.0, 1.0, (2, NJ))
    traj = PreparedTrajectory("p", q_goal, np.array([0.5, 1.5]))
    k.q[:] = q_goal[0] - 0.2 * q_goal[0]
    follower.start(traj, 0.0)
    arm = q_goal[0] + offset * rng.choice([-1.0, 1.0], NJ)  # where the arm is when waypoint 0's time comes
    for t, dt in ((0.5 - 2e-7, 0.002), (0.5 - 1e-7, 1e-7)):
        k.q[:], k.dq[:] = arm, 0.0
        follower.sample(t)
        pid.update(dt_s=dt, g=g, M=M)
    before = k.tau.copy()
    follower.sample(0.5)
    assert follower.rebased
    pid.update(dt_s=1e-7, g=g, M=M)
    assert np.abs(k.tau - before).max() <= 1e-3, np.abs(k.tau - before).max()


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), bandwidth=st.floats(10.0, 40.0))
def test_the_pid_settles_on_a_held_setpoint_against_an_unmodelled_constant_torque(seed, bandwidth):
    """A rigid arm M q'' = tau - g_true at one pose (M, g constant), the law's g off by a constant torque of up
    to a tenth of the joint's effort limit: from 0.05 rad away and at rest, within 3 s the arm is on its setpoint to 1e-6 rad (the
    integral took the torque over)."""
    rng = np.random.default_rng(seed)
    k, pid, follower = _controller(bandwidth, handover_s=0.05, feedforward_filter_s=0.02)
    M, g = _inertia(rng), rng.uniform(-0.5, 0.5, NJ) * LIMIT  # a pose the arm can hold, with room to spare
    g_true = g + rng.uniform(-0.1, 0.1, NJ) * LIMIT
    setpoint = rng.uniform(-1.0, 1.0, NJ)
    q, dq = setpoint + rng.uniform(-0.05, 0.05, NJ), np.zeros(NJ)
    follower.hold(setpoint)
    dt = 0.002
    for tick in range(1500):
        k.q[:], k.dq[:] = q, dq
        follower.sample(tick * dt)
        pid.update(dt_s=dt, g=g, M=M)
        dq = dq + dt * np.linalg.solve(M, k.tau - g_true)  # semi-implicit Euler: velocity first
        q = q + dt * dq
    assert np.abs(q - setpoint).max() <= 1e-6 and np.abs(dq).max() <= 1e-5, (q - setpoint, dq)
