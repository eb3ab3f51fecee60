"""The simulated arm and its loops without a network: physics, limits, brake, determinism, images, recordings."""

from __future__ import annotations

import dataclasses
import inspect
import io
import threading
import time

import numpy as np
import PIL.Image
import pytest

from curvvae.robot.gen3 import GEN3_LIMITS, HOME_Q_RAD
from curvvae.robot.kinematics import Kinematics
from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import RobotEffort, Snapshot
from curvvae.robot.gen3 import ForkMount
from services.sim_robot.config import CameraSettings, SceneSettings, SimRobotSettings
from services.sim_robot.arm import SimArm, SimError
from services.sim_robot.images import png_bytes
from services.sim_robot.inbox import EffortInbox
from services.sim_robot.loops import FreeRunner, LockstepRunner
from services.sim_robot.recording import Recorder, load_recording
from services.sim_robot.snapshot import SnapshotRenderer
from tests.services.runtime.helpers import wait_until

HOME = np.array(HOME_Q_RAD)
LIMIT = np.array(GEN3_LIMITS.effort_nm)


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


@pytest.fixture
def arm():
    with SimArm(q0_rad=HOME_Q_RAD) as a:
        yield a


def _hold(arm, kin, steps):
    for _ in range(steps):
        arm.step(kin.gravity(arm.state().q_rad))


# ------------------------------------------------------------------------------------------- physics


def test_zero_effort_lets_the_arm_fall_under_gravity(arm):
    """The default velocity motors are really off: nothing holds the arm but the efforts."""
    for _ in range(200):  # 0.2 s
        arm.step(np.zeros(7))
    s = arm.state()
    assert np.abs(s.q_rad - HOME).max() > 0.05
    assert np.abs(s.dq_rad_s).max() > 0.3
    assert s.tip_position_m[2] < 0.24  # the fork tip drops
    assert s.sim_time_s == pytest.approx(0.2)


def test_gravity_compensation_holds_the_arm_nearly_still(arm, kin):
    _hold(arm, kin, 1000)  # 1 s
    s = arm.state()
    assert np.abs(s.q_rad - HOME).max() < 1e-3 and np.abs(s.dq_rad_s).max() < 1e-3
    assert np.allclose(s.tau_nm, kin.gravity(s.q_rad), atol=1e-6)  # what was applied is what is reported
    assert np.allclose(s.tip_position_m, [0.5, 0.0, 0.25], atol=0.01)
    assert np.linalg.norm(s.tip_quat_wxyz) == pytest.approx(1.0) and s.tip_quat_wxyz[0] >= 0
    assert s.contacts == ()


def test_efforts_beyond_the_limits_are_saturated_and_counted(arm):
    applied = arm.step(np.array([100.0, -100.0, 38.0, 0.0, 20.0, -9.5, 1.0]))
    assert applied.tolist() == [39.0, -39.0, 38.0, 0.0, 9.0, -9.0, 1.0]
    assert arm.saturations.tolist() == [1, 1, 0, 0, 1, 1, 0]
    assert arm.state().tau_nm.tolist() == applied.tolist()
    arm.step(LIMIT * 2)
    assert arm.saturations.tolist() == [2, 2, 1, 1, 2, 2, 1]


@pytest.mark.parametrize("bad", [[np.nan] + [0.0] * 6, [np.inf] * 7, [0.0] * 6, "x"])
def test_a_non_finite_or_misshaped_effort_is_refused_and_moves_nothing(arm, bad):
    arm.step(np.ones(7))
    before = arm.state()
    with pytest.raises(SimError, match="expected 7 finite efforts"):
        arm.step(bad)
    after = arm.state()
    assert after.sim_time_s == before.sim_time_s and np.array_equal(after.q_rad, before.q_rad)
    assert np.array_equal(after.tau_nm, before.tau_nm)


def test_the_arm_falling_onto_the_table_reports_its_links_in_contact(arm):
    for _ in range(1500):
        arm.step(np.zeros(7))
    s = arm.state()
    assert s.contacts and all(name.endswith("_link") for name in s.contacts)
    assert list(s.contacts) == sorted(s.contacts)
    assert "base_link" not in s.contacts  # the fixed base stands on the table without a contact


def test_brake_holds_the_joints_where_it_engaged_and_an_effort_releases_it(arm):
    for _ in range(30):  # falling at ~0.5 rad/s when the brake comes on
        arm.step(np.zeros(7))
    engaged_at = arm.state().q_rad
    assert arm.step_braked() is True and arm.braking
    for _ in range(500):
        assert arm.step_braked() is False
    held = arm.state()
    assert held.braking and np.abs(held.q_rad - engaged_at).max() < 0.01 and np.abs(held.dq_rad_s).max() < 1e-3
    assert np.abs(held.tau_nm).max() > 1.0  # the brake's holding torque is what is reported
    for _ in range(200):
        arm.step(np.zeros(7))  # torque control again: it falls
    assert not arm.braking and np.abs(arm.state().dq_rad_s).max() > 0.3


def test_reset_puts_the_arm_at_rest_at_the_given_pose(arm):
    for _ in range(50):
        arm.step(np.zeros(7))
    q = HOME + 0.1
    arm.reset(q)
    s = arm.state()
    assert np.allclose(s.q_rad, q) and not s.dq_rad_s.any() and s.sim_time_s == 0.0
    with pytest.raises(SimError):
        arm.reset([0.0] * 6)


def test_same_efforts_give_identical_states(kin):
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 2.0, size=(300, 7))
    runs = []
    for _ in range(2):
        with SimArm(q0_rad=HOME_Q_RAD) as a:
            states = []
            for i in range(300):
                a.step(kin.gravity(a.state().q_rad) + noise[i])
                states.append(a.state())
            runs.append(states)
    for s1, s2 in zip(*runs):
        for field in ("q_rad", "dq_rad_s", "tau_nm", "tip_position_m", "tip_quat_wxyz"):
            assert np.array_equal(getattr(s1, field), getattr(s2, field))


# -------------------------------------------------------------------------------------------- images


def _decoded(png: bytes) -> np.ndarray:
    """The PNG decoded by Pillow: (H, W, 3) uint8, and it must be an 8-bit RGB PNG."""
    with PIL.Image.open(io.BytesIO(png)) as img:
        assert img.format == "PNG" and img.mode == "RGB"
        return np.asarray(img)


def test_png_bytes_encode_the_pixels_exactly():
    rgb = np.random.default_rng(0).integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    assert np.array_equal(_decoded(png_bytes(rgb)), rgb)
    for bad in (rgb.astype(np.float32), rgb[:, :, :2], rgb[:, :, 0], rgb.tolist()):
        with pytest.raises(ValueError, match=r"expected an \(H, W, 3\) uint8 image"):
            png_bytes(bad)


def test_snapshot_is_a_png_of_exactly_the_rendered_pixels_at_the_requested_size(arm):
    arm.reset(HOME + 0.2)
    rgb = arm.snapshot_rgb(200, 120)
    assert rgb.shape == (120, 200, 3) and rgb.dtype == np.uint8
    assert rgb.std() > 12  # a scene, not a blank frame
    png = arm.snapshot_png(200, 120)
    assert np.array_equal(_decoded(png), rgb)  # the renderer is deterministic: the same pose, the same pixels
    Snapshot(png=png, width_px=200, height_px=120, stamp_s=0.0, state_seq=0)  # the contract accepts it
    assert _decoded(arm.snapshot_png()).shape == (arm.camera.height_px, arm.camera.width_px, 3)
    for w, h in ((0, 10), (10, 4097)):
        with pytest.raises(SimError, match="outside 1..4096"):
            arm.snapshot_png(w, h)


def _image(png):
    return _decoded(png).astype(np.float64) / 255.0


def test_the_renderer_process_draws_the_pose_it_is_given_and_restarts_when_it_dies():
    with SnapshotRenderer(mount=ForkMount(), scene=SceneSettings(), camera=CameraSettings()) as renderer, \
            SimArm(q0_rad=HOME_Q_RAD) as arm:
        home = renderer.render(HOME_Q_RAD, 160, 120)
        assert np.array_equal(_image(home), _image(arm.snapshot_png(160, 120)))  # the same scene and camera
        bent = HOME + np.array([0.8, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0])
        assert np.abs(_image(renderer.render(bent, 160, 120)) - _image(home)).max() > 0.2
        assert _image(renderer.render(HOME_Q_RAD)).shape == (240, 320, 3)  # the camera's default size
        with pytest.raises(SimError, match="outside 1..4096"):
            renderer.render(HOME_Q_RAD, 5000, 10)
        renderer._proc.kill()
        assert _image(renderer.render(HOME_Q_RAD, 160, 120)).shape == (120, 160, 3)


def test_rendering_in_the_child_does_not_stall_physics_in_this_process(arm):
    """Inline, pybullet holds the GIL for the whole render (~0.15 s at 1280x960); the child does not."""
    with SnapshotRenderer(mount=ForkMount(), scene=SceneSettings(), camera=CameraSettings()) as renderer:
        renderer.render(HOME_Q_RAD, 16, 16)  # started
        done = threading.Event()

        def snap():
            for _ in range(3):
                renderer.render(HOME_Q_RAD, 1280, 960)
            done.set()
        threading.Thread(target=snap, daemon=True).start()
        gaps, last = [], time.perf_counter()
        while not done.is_set():
            arm.step(np.zeros(7))
            now = time.perf_counter()
            gaps.append(now - last)
            last = now
    assert max(gaps) < 0.05


# ---------------------------------------------------------------------------------------------- settings


def _defaults(cls) -> dict[str, object]:
    return {name: p.default for name, p in inspect.signature(cls.__init__).parameters.items()
            if p.default is not inspect.Parameter.empty}


def test_every_default_of_the_core_is_the_service_settings_default():
    """Tests that build the arm and loops directly run with what the deployed service runs with."""
    s = SimRobotSettings()
    expected = {
        SimArm: {"mount": s.robot.mount(), "physics_hz": s.physics_hz, "scene": s.scene, "food": s.food,
                 "camera": s.camera,
                 "joint_damping_nm_s_rad": s.joint_damping_nm_s_rad, "brake_torque_scale": s.brake_torque_scale},
        FreeRunner: {"effort_timeout_s": s.effort_timeout_s, "spin_s": s.spin_us * 1e-6},
        LockstepRunner: {"republish_s": s.republish_s},
        SnapshotRenderer: {},
    }
    settings_fields = {f.name for f in dataclasses.fields(SimRobotSettings)} | {"mount", "spin_s"}
    for cls, want in expected.items():
        got = _defaults(cls)
        # a new core argument named like a setting must be listed above, so it cannot drift unseen
        assert {k for k in got if k in settings_fields} == set(want), cls.__name__
        assert {k: got[k] for k in want} == want, cls.__name__


# --------------------------------------------------------------------------------------------- recording


def test_a_recording_round_trips_through_npz_without_pickle(arm, kin, tmp_path):
    rec = Recorder(max_rows=10_000)
    states = []
    for i in range(5000):  # more than one block
        arm.step(kin.gravity(arm.state().q_rad))
        if i % 2:
            s = arm.state()
            rec.append(s.sim_time_s, s)
            states.append(s)
    path = rec.save(tmp_path / "runs" / "run.npz", mode="lockstep", physics_hz=1000)
    data = load_recording(path)  # np.load(allow_pickle=False)
    assert data["t_s"].shape == (2500,) and data["q_rad"].shape == (2500, 7) and data["tip_quat_wxyz"].shape == (2500, 4)
    assert np.array_equal(data["q_rad"][-1], states[-1].q_rad) and np.array_equal(data["tau_nm"][7], states[7].tau_nm)
    assert np.array_equal(data["t_s"], [s.sim_time_s for s in states])
    assert data["joint_names"].tolist()[0] == "joint_1" and str(data["mode"]) == "lockstep"


def test_a_recording_stops_at_its_row_limit(arm, tmp_path):
    rec = Recorder(max_rows=3)
    for _ in range(5):
        rec.append(0.0, arm.state())
    assert rec.rows == 3 and rec.full
    assert load_recording(rec.save(tmp_path / "r.npz"))["q_rad"].shape == (3, 7)


# ---------------------------------------------------------------------------------- hand-over helpers


def test_inbox_keeps_the_latest_in_free_mode_and_every_effort_in_order_in_lockstep():
    free = EffortInbox(fifo=False)
    assert free.latest() is None
    free.put(np.zeros(7), 1)
    free.put(np.ones(7), 2)
    assert free.latest().seq == 2 and free.next(0.0) is None
    fifo = EffortInbox(fifo=True, capacity=3)
    for seq in range(5):
        fifo.put(np.zeros(7), seq)
    assert [fifo.next(0.0).seq for _ in range(3)] == [2, 3, 4] and fifo.dropped == 2 and fifo.received == 5
    assert fifo.next(0.01) is None


@pytest.mark.parametrize("payload,reason", [
    (b"\x93garbage", "not_msgpack"),
    (b"", "not_msgpack"),
    (b"\xa5hello", "not_msgpack"),  # a msgpack string, not a map
    (RobotEffort(tau_nm=[0.0] * 7, stamp_s=0.0, seq=0).encode()[:-2], "not_msgpack"),
    (RobotEffort(tau_nm=[0.0] * 7, stamp_s=0.0, seq=0).encode().replace(b"\xa3seq", b"\xa3sex"), "unknown_field"),
    (RobotEffort(tau_nm=[0.0] * 7, stamp_s=0.0, seq=0).encode().replace(b"\xaeschema_version\x01",
                                                                         b"\xaeschema_version\x07"), "schema_version"),
])
def test_refused_messages_get_a_bounded_reason(payload, reason):
    with pytest.raises(ProtoError) as e:
        RobotEffort.decode(payload)
    assert e.value.reason == reason


def test_refused_nan_effort_is_labelled_non_finite():
    import msgpack
    payload = msgpack.packb({"schema_version": 1, "tau_nm": [float("nan")] * 7, "stamp_s": 0.0, "seq": 0})
    with pytest.raises(ProtoError) as e:
        RobotEffort.decode(payload)
    assert e.value.reason == "non_finite"


# --------------------------------------------------------------------------------------------- loops


class _Collect:
    def __init__(self):
        self.msgs = []

    def __call__(self, msg):
        self.msgs.append(msg)


def _running(runner):
    stop = threading.Event()
    thread = threading.Thread(target=runner.run, args=(stop,), daemon=True)
    thread.start()
    return stop, thread


def test_lockstep_publishes_seq_0_at_once_resends_it_while_idle_and_steps_once_per_effort(arm, kin):
    inbox, out = EffortInbox(fifo=True), _Collect()
    runner = LockstepRunner(arm, inbox, out, steps_per_state=2, republish_s=0.01)
    stop, thread = _running(runner)
    try:
        wait_until(lambda: len(out.msgs) >= 3, timeout_s=5)
        assert {(m.seq, m.stamp_s) for m in out.msgs} == {(0, 0.0)}  # re-sends are identical
        for i in range(1, 51):
            inbox.put(kin.gravity(out.msgs[-1].q_rad), i)
            wait_until(lambda: out.msgs[-1].seq == i, timeout_s=5)
    finally:
        stop.set()
        thread.join(5)
    new = {m.seq: m for m in out.msgs}
    assert sorted(new) == list(range(51))
    assert all(new[s].stamp_s == pytest.approx(s * 0.002, abs=1e-12) for s in new)
    assert arm.steps == 100 and runner.stats.states_published == 51
    assert np.abs(new[50].q_rad - HOME).max() < 1e-3


def test_lockstep_runs_are_deterministic(kin):
    def run():
        with SimArm(q0_rad=HOME_Q_RAD) as a:
            inbox, out = EffortInbox(fifo=True), _Collect()
            rng = np.random.default_rng(11)
            for i in range(100):  # queued up front: lockstep takes every one, in order
                inbox.put(rng.normal(0.0, 3.0, size=7), i)
            stop, thread = _running(LockstepRunner(a, inbox, out, steps_per_state=2, republish_s=0.01))
            wait_until(lambda: out.msgs and out.msgs[-1].seq == 100, timeout_s=10)
            stop.set()
            thread.join(5)
            return {m.seq: m for m in out.msgs}
    first, second = run(), run()
    assert sorted(first) == list(range(101))
    assert all(first[s] == second[s] for s in first)  # RobotState equality: every field, exactly


def test_free_running_applies_the_latest_effort_in_real_time_and_brakes_when_efforts_stop(arm, kin):
    """Scenario: no effort yet (held), 0.3 s of gravity compensation at ~500 Hz, then silence: the brake holds."""
    inbox, out = EffortInbox(fifo=False), _Collect()
    runner = FreeRunner(arm, inbox, out, steps_per_state=2, effort_timeout_s=0.05, spin_s=50e-6)
    stop, thread = _running(runner)
    try:
        wait_until(lambda: len(out.msgs) > 20, timeout_s=5)
        assert out.msgs[-1].tau_nm.any() and runner.stats.braking  # held from the start...
        assert runner.stats.brake_engagements == 0  # ...which is not an engagement
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            inbox.put(kin.gravity(out.msgs[-1].q_rad), 0)
            time.sleep(0.002)
        assert not runner.stats.braking
        wait_until(lambda: runner.stats.brake_engagements == 1, timeout_s=2)
        time.sleep(0.1)
    finally:
        stop.set()
        thread.join(5)
    seqs = [m.seq for m in out.msgs]
    stamps = [m.stamp_s for m in out.msgs]
    assert seqs == list(range(len(seqs))) and all(b > a for a, b in zip(stamps, stamps[1:]))
    wall = stamps[-1] - stamps[0]
    assert len(seqs) == pytest.approx(wall * 500, rel=0.3)  # ~500 Hz on a busy 2-core machine
    assert arm.sim_time_s == pytest.approx(wall, rel=0.3)  # real time
    assert np.abs(out.msgs[-1].q_rad - HOME).max() < 0.01  # held, then compensated, then held
    assert runner.stats.braking
