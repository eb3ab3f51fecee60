"""The tick's C module (`_tick.c` via kernel.py): its memory layout as this side expects it, and its
arithmetic against the numpy statement of the control law (oracle.py).

- The layout check passes for the built module and catches two swapped fields of the same size, a
  type or a shape that differs, a missing field, a size that differs.
- Each step on random states and trajectories, from the same state, leaves the block where the law
  says, within rounding (oracle.RTOL), and Pinocchio's configuration vector is Kinematics.configuration's.
  A law that differs (a term, a gain, a sign) is caught.
- Closed loop in lockstep: the same runs (tracking with waypoint crossings, a preemption, arrival, a path
  tolerance abort, a state fault, holds) on the C tick and on the law give the same modes, and efforts
  that agree to rounding.
- Without the module the controller refuses to start, naming it.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from curvvae.native import NativeUnavailable
from curvvae.robot.kinematics import Kinematics
from curvvae_proto.messages import RobotState
from services.rt_controller import kernel as kernel_mod
from services.rt_controller import main as main_mod
from services.rt_controller.config import RtControllerSettings
from services.rt_controller.core import FAULT, HOLD, TRACKING
from services.rt_controller.dynamics import ArmDynamics
from services.rt_controller.kernel import LAYOUT, MODULE, NJ, Kernel, check_layout

from .oracle import LawKernel, agree
from .rig import HOME, LockstepRig, sine_trajectory


def _table():
    module = kernel_mod.load()
    return module.layout(), module.SIZE


def test_the_built_modules_layout_is_the_one_this_side_expects():
    table, size = _table()
    check_layout(table, size)
    assert [row[0] for row in table] == list(LAYOUT.names) and size == LAYOUT.itemsize
    k = Kernel()
    k.q[:] = np.arange(7.0)
    np.testing.assert_array_equal(k.reported[3], np.arange(7.0))  # the reported rows are the fields themselves


def _swapped_offsets(a: str, b: str) -> np.dtype:
    fields = dict(LAYOUT.fields)
    fields[a], fields[b] = (fields[a][0], fields[b][1]), (fields[b][0], fields[a][1])
    return np.dtype({"names": list(LAYOUT.names), "formats": [fields[n][0] for n in LAYOUT.names],
                     "offsets": [fields[n][1] for n in LAYOUT.names], "itemsize": LAYOUT.itemsize})


def test_two_swapped_fields_of_the_same_size_are_caught():
    table, size = _table()
    with pytest.raises(NativeUnavailable, match="field 'kp' is at offset .* this side expects offset"):
        check_layout(table, size, _swapped_offsets("kp", "ki"))  # this side's kp where C has ki
    rows = list(table)
    i, j = LAYOUT.names.index("t_start"), LAYOUT.names.index("t_goal")
    rows[i], rows[j] = (rows[i][0], rows[j][1], *rows[i][2:]), (rows[j][0], rows[i][1], *rows[j][2:])
    with pytest.raises(NativeUnavailable, match="field 't_start' is at offset"):
        check_layout(rows, size)  # the module's t_start where this side has t_goal


def test_a_type_a_shape_a_field_or_a_size_that_differs_is_caught():
    table, size = _table()
    rows = [tuple(r) for r in table]
    k = LAYOUT.names.index("index")
    bad_type = rows[:k] + [(rows[k][0], rows[k][1], "f8", rows[k][3])] + rows[k + 1:]
    with pytest.raises(NativeUnavailable, match="'index' .* type f8"):
        check_layout(bad_type, size)
    k = LAYOUT.names.index("qp")
    bad_shape = rows[:k] + [(rows[k][0], rows[k][1], rows[k][2], (7,))] + rows[k + 1:]
    with pytest.raises(NativeUnavailable, match=r"'qp' .* shape \(7,\)"):
        check_layout(bad_shape, size)
    with pytest.raises(NativeUnavailable, match="has the fields"):
        check_layout(rows[:-1], size)
    with pytest.raises(NativeUnavailable, match="bytes"):
        check_layout(rows, size + 8)


# -- the arithmetic against the law ---------------------------------------------------------------------


def _raw(k: Kernel) -> np.ndarray:
    return np.frombuffer(k.state, dtype=np.uint8)


def _pair(rng) -> tuple[Kernel, LawKernel]:
    """A C kernel and the law with the same random configuration and state."""
    c = Kernel()
    kin = Kinematics()
    layout = kin.configuration_layout()
    c.n_cont[0], c.n_rev[0] = len(layout["cont_j"]), len(layout["rev_j"])
    for name, idx in layout.items():
        getattr(c, name)[:len(idx)] = idx
    for name in ("kp", "ki", "kd"):
        getattr(c, name)[:] = rng.uniform(0, 2000, NJ)
    c.ilim[:] = rng.uniform(0, 50, NJ)
    c.elim[:] = rng.uniform(5, 40, NJ)
    c.vff[0], c.handover_s[0], c.ff_filter_s[0] = rng.uniform(0, 1), rng.choice([0.0, 0.05]), rng.choice([0.0, 0.02])
    c.lo[:], c.hi[:] = rng.uniform(-3, -1, NJ), rng.uniform(1, 3, NJ)
    c.vfault[0], c.path_tol[0] = rng.uniform(0.5, 2), rng.uniform(0.05, 0.5)
    for name in ("q", "dq", "integral", "handover", "dq_ff", "q_goal"):
        getattr(c, name)[:] = rng.normal(0, 0.5, NJ)
    c.arrived[0] = True
    o = LawKernel()
    _raw(o)[:] = _raw(c)
    return c, o


def _same(c: Kernel, o: Kernel, what: str) -> None:
    """The law's step agrees with the C's; then the law goes on from the C's bytes, so each step is judged from
    the same state (rounding differences do not add up over the steps)."""
    agree(c, o, what)
    _raw(o)[:] = _raw(c)


def test_every_step_leaves_the_block_where_the_law_says():
    rng = np.random.default_rng(7)
    dyn = ArmDynamics()
    for case in range(40):
        c, o = _pair(rng)
        n = int(rng.integers(1, 12))
        times = np.cumsum(rng.uniform(0.001, 0.2, n))
        q_traj = rng.uniform(-2, 2, (n, NJ))
        if case % 5 == 0:
            times[min(1, n - 1):] += 1e-10  # a goal at the very instant of a tick: the reference is the goal
        for k in (c, o):
            k.bind(q_rad=q_traj, time_to_goal_s=times)
        t = float(rng.uniform(0, 100))
        for k in (c, o):
            k.start(t)
        _same(c, o, "start")
        for step in range(int(times[-1] / 0.002) + 20):
            t += float(rng.choice([0.002, 0.0021, 0.01]))
            q, dq = rng.normal(0, 0.8, NJ), rng.normal(0, 1.0, NJ) * rng.choice([0.1, 3.0])
            for k in (c, o):
                k.q[:], k.dq[:] = q, dq
            assert c.sample(t) == o.sample(t)
            _same(c, o, f"sample at step {step}")
            assert c.check_state() == o.check_state() and c.path_check() == o.path_check()
            c.configure()
            o.configure()
            _same(c, o, f"configure at step {step}")
            dyn.compute(c.qp[:dyn.kinematics.model.nq])
            dt = float(rng.choice([0.0, 0.002, 0.008]))
            g, M = dyn.gravity_nm, dyn.inertia
            assert c.effort(dt_s=dt, g=g, M=M) == o.effort(dt_s=dt, g=g, M=M)
            _same(c, o, f"effort at step {step}")
            if step % 7 == 3:
                for k in (c, o):
                    k.jump[:] = q
                    k.rebase()
                _same(c, o, "rebase")


def test_the_checks_name_the_joint_the_law_names():
    rng = np.random.default_rng(11)
    c, o = _pair(rng)
    cases = [(np.zeros(NJ), np.zeros(NJ))]
    for j in range(NJ):
        q = np.zeros(NJ)
        q[j] = 5.0
        cases.append((q, np.zeros(NJ)))
        q = np.zeros(NJ)
        q[j] = np.nan
        cases.append((q, np.zeros(NJ)))
        dq = np.zeros(NJ)
        dq[j] = -3.0
        cases.append((np.zeros(NJ), dq))
        dq = np.full(NJ, 0.1)
        dq[j] = np.nan
        cases.append((np.zeros(NJ), dq))
    for q, dq in cases:
        for k in (c, o):
            k.q[:], k.dq[:] = q, dq
            k.q_ref[:] = q * 0.5
        assert c.check_state() == o.check_state() and c.path_check() == o.path_check()


def test_the_configuration_vector_is_kinematics_configuration():
    kin = Kinematics()
    c, _ = _pair(np.random.default_rng(0))
    for q in np.random.default_rng(1).uniform(-7, 7, size=(50, NJ)):
        c.q[:] = q
        c.configure()
        np.testing.assert_allclose(c.qp[:kin.model.nq], kin.configuration(q), rtol=0, atol=1e-15)


def test_pinocchio_fills_both_triangles_of_the_inertia_the_kernel_reads():
    dyn = ArmDynamics()
    for q in np.random.default_rng(0).uniform(-2, 2, size=(20, 7)):
        dyn.update(q)
        np.testing.assert_array_equal(dyn.inertia, dyn.inertia.T)
        assert np.abs(np.tril(dyn.inertia, -1)).max() > 0


def test_bad_arguments_are_refused_naming_them():
    k = Kernel()
    with pytest.raises(ValueError, match="no trajectory bound"):
        k.start(0.0)
    with pytest.raises(ValueError, match=r"bind: q_rad must be a C-contiguous float64 array of shape \(any, 7\), "
                                         r"got float64 of shape \(3, 6\)"):
        k.bind(q_rad=np.zeros((3, 6)), time_to_goal_s=np.ones(3))
    with pytest.raises(ValueError, match="n >= 1 waypoints and n times"):
        k.bind(q_rad=np.zeros((3, 7)), time_to_goal_s=np.ones(2))
    with pytest.raises(ValueError, match=r"effort: g must be .* shape \(7,\), got float64 of shape \(6,\)"):
        k.effort(dt_s=0.002, g=np.zeros(6), M=np.eye(7))
    with pytest.raises(ValueError, match=r"effort: M must be .* shape \(7, 7\), got int64"):
        k.effort(dt_s=0.002, g=np.zeros(7), M=np.eye(7, dtype=np.int64))
    assert k.effort(dt_s=0.002, g=np.zeros(7), M=np.asfortranarray(np.eye(7))) in (True, False)  # either order
    # every argument by name: a positional call, a missing or an unknown name is refused, showing the signature
    with pytest.raises(TypeError, match=r"effort\(\) takes its arguments by name only: it is effort\(\*, dt_s, g, M\)"):
        k.effort(0.002, np.zeros(7), np.eye(7))
    with pytest.raises(TypeError, match="bind.. is missing the argument 'time_to_goal_s'"):
        k.bind(q_rad=np.zeros((3, 7)))
    with pytest.raises(TypeError, match="effort.. got an unexpected argument 'dt'"):
        k.effort(dt=0.002, g=np.zeros(7), M=np.eye(7))
    k.n_cont[0] = 9
    with pytest.raises(ValueError, match="configuration layout"):
        k.configure()


def test_no_write_into_the_block_makes_the_tick_read_past_the_trajectory():
    """The trajectory's length is not in the block; a waypoint index written from Python is clamped."""
    c, o = _pair(np.random.default_rng(5))
    q_traj, times = np.ones((3, NJ)), np.array([0.1, 0.2, 0.3])
    for index in (-(2**62), -1, 2, 2**62):
        for k in (c, o):
            k.bind(q_rad=q_traj, time_to_goal_s=times)
            k.start(0.0)
            k.index[0] = index
            k.t_goal[0] = 0.0  # due for the next waypoint
        assert c.sample(0.15) == o.sample(0.15)
        _same(c, o, f"sample with index {index}")


# -- closed loop ----------------------------------------------------------------------------------------


def _scenario(law: bool):
    """Tracking with waypoint crossings, a preemption, arrival, a disturbance beyond the path tolerance, a
    state fault and its recovery: (efforts, modes, ticks)."""
    with LockstepRig(RtControllerSettings(clock="lockstep"), kernel=LawKernel() if law else None) as rig:
        rig.run(0.1)
        rig.send(sine_trajectory(amplitude_rad=0.2, duration_s=1.6, n=32, start=HOME))
        rig.run(0.8)
        rig.send(sine_trajectory(amplitude_rad=-0.1, duration_s=0.8, n=16, start=rig.core.q_rad.copy(),
                                 trajectory_id="preempt"))
        rig.run(1.2)  # arrives, holds
        rig.send(sine_trajectory(amplitude_rad=0.1, duration_s=1.6, n=32, start=rig.core.q_rad.copy(),
                                 trajectory_id="pushed"))
        rig.run(0.3)
        far = rig.arm.state().to_message(rig.seq, rig.arm.sim_time_s)
        q_far = far.q_rad.copy()
        q_far[1] += 0.25  # the measured angle jumps beyond the path tolerance for one tick
        rig.tick(RobotState(**{**far.__dict__, "q_rad": q_far}).encode())
        rig.run(0.2)
        bad = rig.arm.state().to_message(rig.seq, rig.arm.sim_time_s)
        dq = bad.dq_rad_s.copy()
        dq[3] = 10.0  # an implausible speed: FAULT, then back when the state is plausible again
        rig.tick(RobotState(**{**bad.__dict__, "dq_rad_s": dq}).encode())
        rig.run(0.3)
        r = rig.record.arrays()
        return r["tau_nm"], list(r["mode"]), rig.core.ticks


def test_the_c_tick_gives_the_laws_efforts_and_modes():
    tau_c, modes_c, ticks_c = _scenario(law=False)
    tau_law, modes_law, ticks_law = _scenario(law=True)
    assert modes_c == modes_law and ticks_c == ticks_law
    assert {TRACKING, HOLD, FAULT} <= set(modes_c)
    # each tick's rounding differences (oracle.RTOL) feed back through the simulated arm, whose closed loop is
    # stable (poles at -25 rad/s): they stay at rounding level (5e-13 N·m on this run, efforts up to 20 N·m).
    # 1e-9 N·m leaves a thousandfold margin and is still a millionth of what a wrong law changes.
    np.testing.assert_allclose(tau_c, tau_law, rtol=0, atol=1e-9)


def test_without_the_module_the_controller_refuses_to_start_naming_it(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, MODULE, None)  # what an install that did not build it looks like
    with pytest.raises(NativeUnavailable, match=f"needs the native module {MODULE}, which is not built"):
        Kernel()
    assert main_mod.main(["--clock", "lockstep"]) == 1
    err = capsys.readouterr().err
    assert "start-up failed" in err and MODULE in err and "scripts/setup.sh" in err
