"""The effort law: per-joint PID (D on measurement, clamping anti-windup, bumpless), gravity, inertia, clipping.

Each test runs on the C tick and on the numpy statement of the law (oracle.py)."""

from __future__ import annotations

import numpy as np
import pytest

from curvvae.robot.gen3 import GEN3_LIMITS, HOME_Q_RAD
from services.rt_controller.dynamics import ArmDynamics
from services.rt_controller.kernel import Kernel
from services.rt_controller.pid import JointPid, PidGains

from .oracle import LawKernel

Z = np.zeros(7)
LIMIT = np.array(GEN3_LIMITS.effort_nm)
BIG = np.full(7, 1e9)
_KERNEL = [Kernel]  # the kernel class of the running test


@pytest.fixture(autouse=True, params=[Kernel, LawKernel], ids=["c", "law"])
def _kernel(request):
    _KERNEL[0] = request.param
    yield
    _KERNEL[0] = Kernel


def _pid(kp=0.0, ki=0.0, kd=0.0, i_limit=BIG, limit=BIG, ff=1.0, handover_s=0.0, ff_filter_s=0.0) -> JointPid:
    full = lambda v: np.broadcast_to(np.asarray(v, float), (7,)).copy()  # noqa: E731
    return JointPid(PidGains(full(kp), full(ki), full(kd), full(i_limit), full(limit), ff, handover_s=handover_s,
                             feedforward_filter_s=ff_filter_s), _KERNEL[0]())


def _update(pid, e=Z, dq_ref=Z, dq=Z, g=Z, inertia=None, dt=0.002):
    """One step with error `e` (as reference e, measured 0); `inertia` None: the identity."""
    k = pid._k
    k.q_ref[:], k.q[:], k.dq_ref[:], k.dq[:] = e, 0.0, dq_ref, dq
    pid.update(dt_s=dt, g=np.asarray(g, float), M=np.eye(7) if inertia is None else np.asarray(inertia, float))
    return k.tau.copy()


def test_each_term_is_the_textbook_one():
    e = np.linspace(-0.05, 0.05, 7)
    dq = np.linspace(0.3, -0.3, 7)
    dq_ref = np.full(7, 0.1)
    g = np.arange(7.0)
    np.testing.assert_allclose(_update(_pid(kp=200.0), e=e, g=g), 200.0 * e + g)
    pid = _pid(ki=50.0)
    _update(pid, e=e)
    np.testing.assert_allclose(_update(pid, e=e), 50.0 * e * 0.002 * 2)  # integral of two steps
    # D acts on the measured velocity, plus the reference slope fed forward (ff = 1, then 0.5)
    np.testing.assert_allclose(_update(_pid(kd=10.0), dq_ref=dq_ref, dq=dq), 10.0 * (dq_ref - dq))
    np.testing.assert_allclose(_update(_pid(kd=10.0, ff=0.5), dq_ref=dq_ref, dq=dq), 10.0 * (0.5 * dq_ref - dq))


def test_a_reference_step_changes_the_output_by_kp_only_no_derivative_kick():
    pid = _pid(kp=100.0, kd=20.0)
    before = _update(pid, e=Z, dq=np.full(7, 0.2))
    after = _update(pid, e=np.full(7, 0.01), dq=np.full(7, 0.2))  # the reference jumped 0.01 rad
    np.testing.assert_allclose(after - before, 100.0 * 0.01)


def test_rebasing_is_bumpless_and_the_old_p_action_fades_out():
    pid = _pid(kp=300.0, ki=1000.0, kd=5.0, handover_s=0.05)
    e = np.linspace(-0.02, 0.02, 7)
    for _ in range(10):
        _update(pid, e=e)
    integral = pid.integral.copy()
    before = _update(pid, e=e, dt=0.0)
    jump = -e  # the reference jumps onto the measured angles: the error becomes 0
    pid.rebase(jump)
    after = _update(pid, e=e + jump, dt=0.0)
    np.testing.assert_allclose(after, before, atol=1e-12)
    np.testing.assert_allclose(pid.integral, integral)  # the integral is left alone
    for _ in range(25):  # 50 ms = one time constant later, with the error still 0
        _update(pid, e=Z, dt=0.002)
    np.testing.assert_allclose(pid.handover, 300.0 * e * np.exp(-1.0), rtol=1e-9)
    plain = _pid(kp=300.0)  # handover_s = 0: the effort steps with the reference
    plain.rebase(jump)
    assert not plain.handover.any()


def test_the_fed_forward_slope_is_low_passed():
    pid = _pid(kd=10.0, ff_filter_s=0.02)
    dq_ref = np.full(7, 0.3)  # the reference starts moving at 0.3 rad/s
    first = _update(pid, dq_ref=dq_ref)
    np.testing.assert_allclose(first, 10.0 * 0.3 * (1 - np.exp(-0.1)))
    for _ in range(9):
        tau = _update(pid, dq_ref=dq_ref)  # 10 ticks = one time constant
    np.testing.assert_allclose(tau, 10.0 * 0.3 * (1 - np.exp(-1.0)))
    pid.reset(dq_ref)
    np.testing.assert_allclose(_update(pid, dq_ref=dq_ref), 3.0)


def test_the_integral_is_clamped_and_does_not_wind_up_into_a_saturated_output():
    pid = _pid(ki=1000.0, i_limit=np.full(7, 2.0))
    for _ in range(1000):
        _update(pid, e=np.full(7, 1.0))
    np.testing.assert_allclose(pid.integral, 2.0)
    # saturated at the effort limit with the error pushing further: the integral stays where it was
    pid = _pid(kp=100.0, ki=1000.0, limit=LIMIT)
    tau = _update(pid, e=np.full(7, 1.0))
    np.testing.assert_allclose(tau, LIMIT)
    assert pid.saturated.all() and not pid.integral.any()
    # an error that brings the output back inside the limits integrates normally
    _update(pid, e=np.full(7, -0.01))
    np.testing.assert_allclose(pid.integral, 1000.0 * -0.01 * 0.002)
    assert not pid.saturated.any()


def test_efforts_are_clipped_to_each_joints_limit_and_what_is_returned_is_what_was_applied():
    pid = _pid(kp=1e4, limit=LIMIT)
    tau = _update(pid, e=np.array([1, -1, 1, -1, 1, -1, 1.0]))
    np.testing.assert_allclose(tau, LIMIT * [1, -1, 1, -1, 1, -1, 1])
    np.testing.assert_allclose(pid.raw_nm, 1e4 * np.array([1, -1, 1, -1, 1, -1, 1.0]))
    assert pid.saturated.all()


def test_the_pid_output_is_an_acceleration_scaled_by_the_joint_space_inertia():
    dyn = ArmDynamics()
    dyn.update(np.array(HOME_Q_RAD))
    M = dyn.inertia
    np.testing.assert_allclose(M, M.T)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    e = np.linspace(-0.01, 0.01, 7)
    tau = _update(_pid(kp=500.0), e=e, g=dyn.gravity_nm, inertia=M)
    np.testing.assert_allclose(tau, dyn.gravity_nm + M @ (500.0 * e))


def test_bandwidth_gains_put_the_three_poles_at_minus_omega():
    gains = PidGains.from_bandwidth(np.full(7, 25.0), BIG, BIG)
    # unit inertia: s^3 + kd s^2 + kp s + ki
    roots = np.roots([1.0, gains.kd[0], gains.kp[0], gains.ki[0]])
    np.testing.assert_allclose(roots.real, -25.0, atol=0.05)


def test_random_inputs_never_give_an_effort_outside_the_limits():
    """Seeded property test over random gains, errors, velocities, gravity and inertia."""
    rng = np.random.default_rng(3)
    for _ in range(300):
        pid = _pid(kp=rng.uniform(0, 5e3), ki=rng.uniform(0, 2e4), kd=rng.uniform(0, 200),
                   i_limit=rng.uniform(0, 100, 7), limit=LIMIT)
        A = rng.normal(size=(7, 7))
        for _ in range(5):
            tau = _update(pid, e=rng.normal(0, 0.5, 7), dq_ref=rng.normal(0, 1, 7), dq=rng.normal(0, 1, 7),
                          g=rng.normal(0, 30, 7), inertia=A @ A.T + 1e-3 * np.eye(7))
            assert np.all(np.abs(tau) <= LIMIT) and np.all(np.isfinite(tau))
            assert np.all(np.abs(pid.integral) <= pid.gains.i_limit + 1e-12)


@pytest.mark.parametrize("field,values,words", [
    ("kp", [1.0] * 6 + [-1.0], "kp of joint_7"),
    ("kd", [1.0] * 6 + [float("nan")], "kd of joint_7"),
    ("ki", [1.0] * 6, "one value per joint"),
])
def test_bad_gains_are_refused_naming_the_joint(field, values, words):
    kwargs = {k: [1.0] * 7 for k in ("kp", "ki", "kd", "i_limit", "effort_limit_nm")}
    kwargs[field] = values
    with pytest.raises(ValueError, match=words):
        PidGains(**kwargs)
