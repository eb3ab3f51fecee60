"""The sim robot as its own process, driven the way the rt controller drives it.

Scenario (lockstep): start `python -m services.sim_robot.main --mode lockstep` on a
free loopback port (mesh and multicast off) with its metrics on another free
port and a recording path; from an independent Zenoh session, wait for state
seq 0, then send one gravity-compensating RobotEffort per received state and
check seq / stamps / pose; send garbage, wrong-schema and NaN efforts and check
that nothing moves, that /metrics counts them by reason and that the reject
events are rate-limited; take snapshots; SIGTERM and read the recording.
A second, shorter scenario runs the free (real-time) mode; a third places banana slices
and reads them through the food queryables, and sends them bad requests.
"""

from __future__ import annotations

import contextlib
import io
import signal
import threading
import time
import urllib.request

import matplotlib.image
import msgpack
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from curvvae.robot.gen3 import HOME_Q_RAD
from curvvae.robot.kinematics import Kinematics
from curvvae_proto.keys import KEYS
from curvvae_proto.messages import (
    ErrorReply, Event, FoodPlaceRequest, FoodState, RobotEffort, RobotState, Snapshot, SnapshotRequest,
)
from services.runtime.session import open_session
from services.sim_robot.recording import load_recording
from tests.services.runtime.helpers import free_port, isolated_flags, isolated_settings, spawn, wait_until

HOME = np.array(HOME_Q_RAD)


class Sim:
    def __init__(self, *args: str):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.metrics_port = free_port()
        self.proc = spawn("services.sim_robot.main", *isolated_flags(listen=[self.endpoint]),
                          "--metrics-port", str(self.metrics_port), *args)

    def metrics(self) -> dict[tuple[str, tuple], float]:
        text = urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=5).read().decode()
        return {(s.name, tuple(sorted(s.labels.items()))): s.value
                for fam in text_string_to_metric_families(text) for s in fam.samples}


class Listener:
    """Collects RobotStates and sim events from a client session."""

    def __init__(self, session):
        self.states: list[RobotState] = []
        self.events: list[Event] = []
        self.cond = threading.Condition()
        self._subs = [session.declare_subscriber(KEYS.robot_state, self._on_state),
                      session.declare_subscriber(KEYS.events("sim_robot"), self._on_event)]

    def _on_state(self, sample):
        with self.cond:
            self.states.append(RobotState.decode(sample.payload.to_bytes()))
            self.cond.notify_all()

    def _on_event(self, sample):
        self.events.append(Event.decode(sample.payload.to_bytes()))

    def wait_seq(self, seq: int, timeout_s: float = 10.0) -> RobotState:
        with self.cond:
            assert self.cond.wait_for(lambda: self.states and self.states[-1].seq >= seq, timeout_s), \
                f"no state with seq {seq}"
            return self.states[-1]

    def close(self):
        for s in self._subs:
            s.undeclare()


@contextlib.contextmanager
def _client(sim: Sim):
    with open_session(isolated_settings("test_controller", connect=[sim.endpoint])) as session:
        listener = Listener(session)
        try:
            yield session, listener
        finally:
            listener.close()


def _stop(sim: Sim) -> float:
    t0 = time.monotonic()
    sim.proc.send_signal(signal.SIGTERM)
    rc = sim.proc.wait(timeout=10)
    assert rc == 0, sim.proc.stderr.read()
    return time.monotonic() - t0


@pytest.fixture
def lockstep(tmp_path):
    sim = Sim("--mode", "lockstep", "--republish-s", "0.02", "--record-path", str(tmp_path / "run.npz"))
    try:
        yield sim
    finally:
        if sim.proc.poll() is None:
            sim.proc.kill()
        sim.proc.wait(timeout=10)


def _get(session, payload: bytes = b""):
    replies = list(session.get(KEYS.robot_snapshot, payload=payload, timeout=10))
    assert len(replies) == 1
    return replies[0]


def test_lockstep_sim_steps_once_per_effort_refuses_garbage_serves_snapshots_and_stops_on_sigterm(lockstep, tmp_path):
    sim, kin = lockstep, Kinematics()
    with _client(sim) as (session, listener):
        first = listener.wait_seq(0, timeout_s=30)  # re-sent every 20 ms until a controller starts
        assert (first.seq, first.stamp_s) == (0, 0.0) and np.allclose(first.q_rad, HOME)
        efforts = session.declare_publisher(KEYS.robot_effort)

        state = first
        for i in range(1, 101):  # 0.2 s simulated, holding the pose against gravity
            efforts.put(RobotEffort(tau_nm=kin.gravity(state.q_rad), stamp_s=time.monotonic(), seq=i).encode())
            state = listener.wait_seq(i)
            assert state.seq == i and state.stamp_s == pytest.approx(i * 0.002, abs=1e-9)
        assert np.abs(state.q_rad - HOME).max() < 1e-3
        assert np.allclose(state.tau_nm, kin.gravity(listener.states[-2].q_rad), atol=1e-9)

        # garbage on robot/effort: counted, reported (rate-limited), and nothing is stepped
        nan_effort = msgpack.packb({"schema_version": 1, "tau_nm": [float("nan")] * 7, "stamp_s": 0.0, "seq": 1})
        wrong_schema = msgpack.packb({"schema_version": 1, "torques": [0.0] * 7, "stamp_s": 0.0, "seq": 1})
        for _ in range(100):
            for payload in (b"\x00\xffgarbage", wrong_schema, nan_effort):
                efforts.put(payload)
        wait_until(lambda: sum(v for (n, _), v in sim.metrics().items()
                               if n == "curvvae_sim_robot_bad_messages_total") >= 300, timeout_s=10)
        time.sleep(0.1)  # several re-sends later
        assert listener.states[-1].seq == 100 and listener.states[-1] == state  # unchanged, same seq and stamp
        m = sim.metrics()
        key = KEYS.robot_effort
        for reason in ("not_msgpack", "unknown_field", "non_finite"):
            assert m[("curvvae_sim_robot_bad_messages_total", (("key", key), ("reason", reason)))] == 100
        assert m[("curvvae_sim_robot_efforts_received_total", ())] == 100
        assert m[("curvvae_sim_robot_steps_total", ())] == 200
        assert m[("curvvae_sim_robot_states_published_total", ())] == 101
        rejects = [e for e in listener.events if e.code == "bad_message"]
        assert 3 <= len(rejects) <= 6  # one per reason per second, not 300
        assert {e.details["reason"] for e in rejects} == {"not_msgpack", "unknown_field", "non_finite"}
        assert any("RobotEffort.tau_nm: expected a finite number" in e.message for e in rejects)

        # the next good effort continues where it stopped
        efforts.put(RobotEffort(tau_nm=kin.gravity(state.q_rad), stamp_s=0.0, seq=101).encode())
        assert listener.wait_seq(101).stamp_s == pytest.approx(0.202, abs=1e-9)

        # snapshots: requested size, configured size, refused size
        reply = _get(session, SnapshotRequest(width_px=160, height_px=96).encode())
        snap = Snapshot.decode(reply.ok.payload.to_bytes())
        assert (snap.width_px, snap.height_px, snap.state_seq) == (160, 96, 101)
        assert snap.stamp_s == pytest.approx(0.202, abs=1e-9)
        assert matplotlib.image.imread(io.BytesIO(snap.png), format="png").shape == (96, 160, 3)
        default = Snapshot.decode(_get(session).ok.payload.to_bytes())
        assert (default.width_px, default.height_px) == (320, 240)
        err = _get(session, msgpack.packb({"schema_version": 1, "width_px": 5000, "height_px": 10})).err
        assert err is not None
        refused = ErrorReply.decode(err.payload.to_bytes())
        assert refused.code == "bad_request" and "SnapshotRequest.width_px" in refused.message
        efforts.undeclare()

        assert _stop(sim) < 2.0
    run = load_recording(tmp_path / "run.npz")
    assert run["t_s"].shape == (102,) and run["q_rad"].shape == (102, 7)
    assert run["t_s"][-1] == pytest.approx(0.202) and str(run["mode"]) == "lockstep"


def test_free_sim_holds_until_efforts_come_publishes_500_hz_and_brakes_when_they_stop():
    """Scenario (free mode): held from the start; 0.4 s of efforts at ~500 Hz; silence engages the brake."""
    sim, kin = Sim("--mode", "free"), Kinematics()
    try:
        with _client(sim) as (session, listener):
            listener.wait_seq(10, timeout_s=30)
            assert sim.metrics()[("curvvae_sim_robot_braking_bool", ())] == 1.0
            efforts = session.declare_publisher(KEYS.robot_effort)
            t_end = time.monotonic() + 0.4
            i = 0
            while time.monotonic() < t_end:
                efforts.put(RobotEffort(tau_nm=kin.gravity(listener.states[-1].q_rad), stamp_s=time.monotonic(),
                                        seq=i).encode())
                i += 1
                time.sleep(0.002)
            efforts.put(b"garbage")  # refused: it neither moves the arm nor keeps the brake off
            wait_until(lambda: sim.metrics()[("curvvae_sim_robot_brake_engagements_total", ())] == 1, timeout_s=5)
            efforts.undeclare()
            window = [s for s in listener.states if s.stamp_s > listener.states[-1].stamp_s - 0.3]
            m = sim.metrics()
            assert m[("curvvae_sim_robot_braking_bool", ())] == 1.0
            assert np.abs(listener.states[-1].q_rad - HOME).max() < 0.01
            seqs = [s.seq for s in listener.states]
            assert all(b > a for a, b in zip(seqs, seqs[1:]))  # in order, no repeats
            # states are sent with congestion control DROP (latest wins): a starved receiver may miss a few
            assert len(seqs) >= 0.9 * (seqs[-1] - seqs[0] + 1)
            assert len(window) == pytest.approx(150, rel=0.3)  # ~500 Hz
            assert m[("curvvae_sim_robot_real_time_factor_ratio", ())] == pytest.approx(1.0, rel=0.2)
            assert any(e.code == "brake_engaged" for e in listener.events)
            assert _stop(sim) < 2.0
    finally:
        if sim.proc.poll() is None:
            sim.proc.kill()
        sim.proc.wait(timeout=10)


def test_start_up_fails_clearly_on_bad_settings():
    proc = spawn("services.sim_robot.main", *isolated_flags(listen=[f"tcp/127.0.0.1:{free_port()}"]),
                 "--physics-hz", "1000", "--state-hz", "300")
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and "state_hz 300 must divide physics_hz 1000" in err


def _food(session, key: str, payload: bytes = b"") -> FoodState | ErrorReply:
    replies = list(session.get(key, payload=payload, timeout=10))
    assert len(replies) == 1
    r = replies[0]
    return FoodState.decode(r.ok.payload.to_bytes()) if r.ok is not None else ErrorReply.decode(r.err.payload.to_bytes())


def test_the_food_queryables_place_a_slice_read_it_and_refuse_bad_requests(lockstep):
    """Scenario (lockstep, no efforts: the arm held at home above the plate): the start-up slice on the mark;
    place on ceramic with a seeded jitter, again with the same seed, with the defaults, with a friction;
    read the state; then garbage, a preset and a friction together, an unknown preset, a state query with a
    payload: each an ErrorReply naming the problem, the slice untouched."""
    sim = lockstep
    with _client(sim) as (session, listener):
        first = listener.wait_seq(0, timeout_s=30)
        start = _food(session, KEYS.robot_food_state)
        assert isinstance(start, FoodState) and (start.placement, start.plate, start.request_id) == (0, "paper", "")
        assert np.allclose(start.position_m, start.marked_m) and np.allclose(start.marked_m, [0.5, 0.0, 0.0225])
        assert start.on_plate and not start.skewered and start.stamp_s == first.stamp_s == 0.0  # simulated time

        place = FoodPlaceRequest(plate="ceramic", jitter_m=0.01, seed=5, request_id="trial-1").encode()
        placed = _food(session, KEYS.robot_food_place, place)
        assert (placed.plate, placed.friction, placed.placement, placed.request_id) == ("ceramic", 0.25, 1, "trial-1")
        offset = placed.placed_m - placed.marked_m
        assert 0.0 < np.hypot(*offset[:2]) <= 0.01 and offset[2] == 0.0
        assert np.array_equal(_food(session, KEYS.robot_food_place, place).placed_m, placed.placed_m)  # same seed
        now = _food(session, KEYS.robot_food_state)
        assert (now.placement, now.request_id, now.plate) == (2, "trial-1", "ceramic")
        assert np.array_equal(now.position_m, placed.placed_m) and not now.displacement_m.any()

        defaults = _food(session, KEYS.robot_food_place)  # no payload: the configured preset and jitter
        assert defaults.plate == "paper" and np.hypot(*(defaults.placed_m - defaults.marked_m)[:2]) <= 0.005
        custom = _food(session, KEYS.robot_food_place, FoodPlaceRequest(friction=0.375).encode())
        assert (custom.plate, custom.friction, custom.placement) == ("custom", 0.375, 4)

        for payload, words in [
            (b"\x00garbage", "food placement refused: FoodPlaceRequest"),
            (msgpack.packb({"schema_version": 1, "plate": "paper", "friction": 0.3}), "FoodPlaceRequest.friction: a "
             "plate preset ('paper') and a friction (0.3) are given: give one"),
            (msgpack.packb({"schema_version": 1, "plate": "glass"}), "FoodPlaceRequest.plate: expected one of "
             "'', 'paper', 'ceramic', got 'glass'"),
            (msgpack.packb({"schema_version": 1, "jitter_m": 0.5}), "FoodPlaceRequest.jitter_m: expected a number in "
             "[0, 0.05], got 0.5"),
        ]:
            refused = _food(session, KEYS.robot_food_place, payload)
            assert isinstance(refused, ErrorReply) and refused.code == "bad_request" and words in refused.message
        refused = _food(session, KEYS.robot_food_state, b"\x80")
        assert isinstance(refused, ErrorReply) and "robot/food/state takes no payload, got 1 bytes" in refused.message
        after = _food(session, KEYS.robot_food_state)
        assert (after.placement, after.plate, after.friction) == (4, "custom", 0.375)  # untouched

        wait_until(lambda: sum(e.code == "food_placed" for e in listener.events) == 4, timeout_s=5)
        placed_events = [e for e in listener.events if e.code == "food_placed"]
        assert placed_events[0].details["request_id"] == "trial-1" and placed_events[0].details["plate"] == "ceramic"
        m = sim.metrics()
        assert m[("curvvae_sim_robot_food_queries_total", (("outcome", "ok"), ("query", "place")))] == 4
        assert m[("curvvae_sim_robot_food_queries_total", (("outcome", "bad_request"), ("query", "place")))] == 4
        assert m[("curvvae_sim_robot_food_queries_total", (("outcome", "bad_request"), ("query", "state")))] == 1
        assert m[("curvvae_sim_robot_food_events_total", (("code", "food_punctured"),))] == 0
