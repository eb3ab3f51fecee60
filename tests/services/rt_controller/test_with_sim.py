"""The controller and the sim robot as two real processes in lockstep, watched and driven from outside.

Scenario: start `python -m services.rt_controller.main --clock lockstep` listening
on a free loopback port, and `python -m services.sim_robot.main --mode lockstep`
connecting to it (mesh and multicast off, metrics on free ports). An
independent Zenoh session (this test) connects to both, subscribes to
controller/state, the controller's events and robot/state, and:

1. sends a joint trajectory and measures, from the sim's own states, how well
   it was tracked;
2. sends garbage on every input key (controller/trajectory, robot/state,
   robot/effort) and checks that nothing moved, that /metrics counted it and
   that the reject events were rate-limited;
3. SIGKILLs the sim mid-trajectory: the controller faults (stale state);
   restarts it as a new process standing where the old one stopped: the
   controller holds that pose, without a jump.
"""

from __future__ import annotations

import signal
import threading
import time
import urllib.request

import msgpack
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from curvvae_proto.codec import ProtoError
from curvvae_proto.keys import KEYS
from curvvae_proto.messages import ControllerState, Event, JointTrajectory, RobotState
from services.runtime.session import open_session
from tests.services.runtime.helpers import free_port, isolated_flags, isolated_settings, spawn, wait_until

from .rig import HOME, desired, sine_trajectory


class Proc:
    """One service process on its own loopback endpoint and metrics port."""

    def __init__(self, module: str, *args: str, listen: str | None = None, connect: str | None = None):
        self.module, self.args = module, args
        self.endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
        self.connect = connect
        self.metrics_port = free_port()
        self.start()

    def start(self, *extra: str) -> None:
        flags = isolated_flags(listen=[self.endpoint], connect=[self.connect] if self.connect else [])
        self.proc = spawn(self.module, *flags, "--metrics-port", str(self.metrics_port), *self.args, *extra)

    def metrics(self) -> dict[tuple[str, tuple], float]:
        text = urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=5).read().decode()
        return {(s.name, tuple(sorted(s.labels.items()))): s.value
                for fam in text_string_to_metric_families(text) for s in fam.samples}

    def metric(self, name: str, **labels: str) -> float:
        want = set(labels.items())
        return sum(v for (n, ls), v in self.metrics().items() if n == name and want <= set(ls))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except Exception:
                self.proc.kill()
        self.proc.wait(timeout=10)


class Watch:
    """What the test sees from outside: controller states, controller events, robot states."""

    def __init__(self, session):
        self.status: list[ControllerState] = []
        self.events: list[Event] = []
        self.states: list[RobotState] = []
        self.lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(KEYS.controller_state, self._on(self.status, ControllerState)),
            session.declare_subscriber(KEYS.events("rt_controller"), self._on(self.events, Event)),
            session.declare_subscriber(KEYS.robot_state, self._on(self.states, RobotState)),
        ]

    def _on(self, into: list, cls):
        def handler(sample):
            try:
                msg = cls.decode(sample.payload.to_bytes())
            except ProtoError:  # the garbage this test itself publishes on robot/state
                return
            with self.lock:
                into.append(msg)
        return handler

    def event(self, code: str, timeout_s: float = 20.0, **details) -> Event:
        def find():
            with self.lock:
                return next((e for e in self.events if e.code == code
                             and all(e.details.get(k) == v for k, v in details.items())), None)
        return wait_until(find, timeout_s=timeout_s)

    def mode(self, mode: str, timeout_s: float = 20.0) -> ControllerState:
        def find():
            with self.lock:
                return self.status[-1] if self.status and self.status[-1].mode == mode else None
        return wait_until(find, timeout_s=timeout_s)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


@pytest.fixture(scope="module")
def stack():
    ctl = Proc("services.rt_controller.main", "--clock", "lockstep", "--lockstep-stale-timeout-s", "0.3")
    sim = Proc("services.sim_robot.main", "--mode", "lockstep", "--republish-s", "0.02", connect=ctl.endpoint)
    try:
        with open_session(isolated_settings("test_operator", connect=[ctl.endpoint, sim.endpoint])) as session:
            watch = Watch(session)
            try:
                watch.mode("IDLE", timeout_s=60)  # both up, the controller holding the start pose
                yield ctl, sim, session, watch
            finally:
                watch.close()
    finally:
        for p in (sim, ctl):
            p.stop()


def _send(session, traj: JointTrajectory) -> None:
    session.put(KEYS.controller_trajectory, traj.encode())


def test_a_trajectory_sent_from_outside_is_tracked_in_lockstep(stack):
    ctl, sim, session, watch = stack
    traj = sine_trajectory(amplitude_rad=0.15, duration_s=1.6, n=16, trajectory_id="outside")
    _send(session, traj)
    t0 = watch.event("tracking", trajectory_id="outside").details["t0_s"]
    watch.event("trajectory_done", trajectory_id="outside")
    with watch.lock:
        states = list(watch.states)
    start = next(s for s in states if s.stamp_s == pytest.approx(t0, abs=1e-9))  # the tick that took it
    during = [s for s in states if t0 <= s.stamp_s < t0 + traj.time_to_goal_s[-1]]
    assert len(during) >= 0.95 * 1.6 / 0.002  # (nearly) every state of the run reached this session
    q = np.array([s.q_rad for s in during])
    error = q - desired(traj, start.q_rad, np.array([s.stamp_s for s in during]) - t0)
    rms, worst = np.sqrt((error**2).mean(axis=0)), np.abs(error).max(axis=0)
    print(f"across processes: rms {np.round(rms * 1e3, 2)} mrad, max {np.round(worst * 1e3, 2)} mrad")
    assert np.all(rms <= 0.01) and np.all(worst <= 0.03)
    final = watch.mode("HOLD")
    np.testing.assert_allclose(final.q_cmd_rad, traj.q_rad[-1])
    assert ctl.metric("curvvae_rt_controller_trajectories_total", outcome="accepted") >= 1


def _raw_trajectory(**override) -> bytes:
    base = JointTrajectory(trajectory_id="g", q_rad=np.tile(HOME, (2, 1)), time_to_goal_s=[0.5, 1.0],
                           stamp_s=0.0, seq=0).to_dict()
    q = np.asarray(override.pop("q_rad", base["q_rad"]), "<f8")
    arr = {"dtype": "<f8", "shape": list(q.shape), "data": q.tobytes()}
    t = np.asarray(base["time_to_goal_s"], "<f8")
    return msgpack.packb({"schema_version": 1, **base, "q_rad": arr,
                          "time_to_goal_s": {"dtype": "<f8", "shape": [2], "data": t.tobytes()}, **override})


def test_garbage_on_every_input_key_changes_nothing_and_is_counted(stack):
    ctl, sim, session, watch = stack
    before = wait_until(lambda: watch.status[-1] if watch.status[-1].mode in ("IDLE", "HOLD") else None)
    bad_traj = [b"\x00garbage", b"", _raw_trajectory(q_rad=np.full((2, 7), np.nan)),
                _raw_trajectory(q_rad=np.zeros((2, 6))), msgpack.packb({"schema_version": 7})]
    bad_state = [b"\xc1garbage", msgpack.packb({"schema_version": 1, "q_rad": [float("nan")] * 7})]
    counted = lambda name, **kw: ctl.metric(name, **kw)  # noqa: E731
    traj0 = counted("curvvae_rt_controller_bad_messages_total", input="trajectory")
    state0 = counted("curvvae_rt_controller_bad_messages_total", input="robot_state")
    effort0 = sim.metric("curvvae_sim_robot_bad_messages_total")
    n_events0 = len([e for e in watch.events if e.code == "bad_trajectory"])
    for i in range(20):  # 20 of each, spaced so that none is lost to latest-wins before it is seen
        session.put(KEYS.controller_trajectory, bad_traj[i % len(bad_traj)])
        session.put(KEYS.robot_state, bad_state[i % len(bad_state)])
        session.put(KEYS.robot_effort, b"\xff\x00 not an effort")
        time.sleep(0.01)
    wait_until(lambda: counted("curvvae_rt_controller_bad_messages_total", input="trajectory") - traj0 == 20,
               timeout_s=10)
    wait_until(lambda: counted("curvvae_rt_controller_bad_messages_total", input="robot_state") - state0 >= 10,
               timeout_s=10)
    wait_until(lambda: sim.metric("curvvae_sim_robot_bad_messages_total") - effort0 >= 10, timeout_s=10)
    assert counted("curvvae_rt_controller_bad_messages_total", input="robot_state") - state0 <= 20
    # nothing changed: same mode, same trajectory, same hold pose, the arm where it was
    time.sleep(0.3)
    after = watch.status[-1]
    assert (after.mode, after.trajectory_id) == (before.mode, before.trajectory_id)
    np.testing.assert_allclose(after.q_cmd_rad, before.q_cmd_rad)
    assert np.abs(after.tracking_error_rad).max() < 1e-3
    assert counted("curvvae_rt_controller_mode_state", curvvae_rt_controller_mode_state="FAULT") == 0
    # reject events: the first at once, the rest summarised (at most one per second per code)
    mine = lambda: [e for e in watch.events if e.code == "bad_trajectory"][n_events0:]  # noqa: E731
    wait_until(lambda: sum(e.details["count"] for e in mine()) >= 20, timeout_s=5)
    mine = mine()
    assert 1 <= len(mine) <= 3 and sum(e.details["count"] for e in mine) == 20
    assert all(e.level == "warning" for e in mine)


def test_trajectories_the_checks_refuse_are_refused_with_their_reasons_and_the_controller_goes_on(stack):
    ctl, sim, session, watch = stack
    before = wait_until(lambda: watch.status[-1] if watch.status[-1].mode in ("IDLE", "HOLD") else None)
    far = HOME + np.array([0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0])  # 0.5 rad in 0.1 s: past the velocity limit
    past = HOME.copy()
    past[3] = 3.0  # joint 4 beyond its limit
    _send(session, JointTrajectory(trajectory_id="too-fast", q_rad=np.tile(far, (2, 1)), time_to_goal_s=[0.1, 1.0],
                                   stamp_s=0.0, seq=0))
    watch.event("refused_start_velocity", trajectory_id="too-fast")
    _send(session, JointTrajectory(trajectory_id="too-far", q_rad=np.vstack([HOME, past]), time_to_goal_s=[0.5, 5.0],
                                   stamp_s=0.0, seq=1))
    event = watch.event("refused_position_limit", trajectory_id="too-far")
    assert event.level == "warning" and event.details["joint"] == "joint_4"
    time.sleep(0.3)  # still alive and publishing, nothing moved
    after = watch.status[-1]
    assert (after.mode, after.trajectory_id) == (before.mode, before.trajectory_id) and after.seq > before.seq
    np.testing.assert_allclose(after.q_cmd_rad, before.q_cmd_rad)


def test_a_killed_sim_faults_the_controller_and_a_restarted_one_is_held_where_it_stands(stack):
    ctl, sim, session, watch = stack
    trips0 = ctl.metric("curvvae_rt_controller_watchdog_trips_total")
    _send(session, sine_trajectory(amplitude_rad=0.1, duration_s=6.4, n=64, trajectory_id="interrupted"))
    watch.event("tracking", trajectory_id="interrupted")
    wait_until(lambda: watch.status[-1].trajectory_id == "interrupted" and watch.status[-1].progress > 0.05,
               timeout_s=20)
    sim.proc.kill()  # SIGKILL: no goodbye
    sim.proc.wait(timeout=10)
    with watch.lock:
        seen_before = len(watch.states)
    fault = watch.mode("FAULT", timeout_s=10)
    assert "no robot state" in fault.reason and "safe hold" in fault.reason
    with watch.lock:
        q_last = watch.states[-1].q_rad
    # the restarted sim stands where the old one stopped (a real arm keeps its pose across a driver restart)
    sim.start("--initial-q-rad", ",".join(repr(float(x)) for x in q_last))
    restored = watch.event("state_restored", timeout_s=60)
    assert restored.level == "info"
    time.sleep(1.0)  # held for a second (500 lockstep ticks at least)
    held = watch.mode("HOLD")
    np.testing.assert_allclose(held.q_cmd_rad, q_last, atol=1e-9)  # the hold pose is where the arm was
    assert np.abs(held.tracking_error_rad).max() < 1e-3  # and it is still there: no jump, no drift
    with watch.lock:
        fresh = watch.states[seen_before:]
    if fresh:  # the new sim's own view, if this session has reconnected to it already
        assert np.abs(fresh[-1].q_rad - q_last).max() < 1e-3
    assert ctl.metric("curvvae_rt_controller_watchdog_trips_total") - trips0 == 1
    assert ctl.proc.poll() is None  # the controller rode it out


def test_sigterm_stops_the_controller_cleanly_within_two_seconds(stack):
    """Last in this module: it ends the shared stack's controller."""
    ctl, sim, session, watch = stack
    t0 = time.monotonic()
    ctl.proc.send_signal(signal.SIGTERM)
    assert ctl.proc.wait(timeout=10) == 0
    assert time.monotonic() - t0 < 2.0
    assert "rt_controller stopped" in ctl.proc.stderr.read()
