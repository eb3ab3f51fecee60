"""The C tick (_tick.c via fasttick.py) against the numpy tick and the codec it stands in for.

- The RobotState fast decoder accepts only what RobotState.decode accepts, with the same values
  (real messages, mutated bytes, non-canonical encodings); the RobotEffort encoder writes the
  codec's bytes exactly.
- Closed loop in lockstep: the same runs (tracking with waypoint crossings, a preemption, a path
  tolerance abort, a state fault, holds) with the C tick and with numpy only give the same efforts
  and the same modes, and the C tick runs nearly every tick.
"""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import RobotEffort, RobotState
from services.rt_controller import fasttick
from services.rt_controller.config import RtControllerSettings
from services.rt_controller.core import FAULT, HOLD, TRACKING
from services.rt_controller.dynamics import ArmDynamics

from .rig import HOME, LockstepRig, sine_trajectory

pytestmark = pytest.mark.skipif(fasttick.kernel_unavailable() is not None,
                                reason=f"no C tick: {fasttick.kernel_unavailable()}")
SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(-1e6, 1e6, allow_nan=False)
labels = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7e), min_size=1, max_size=40) | st.text(
    min_size=1, max_size=64)


def _state(q, dq, tau, tip, quat, contacts, stamp, seq) -> RobotState:
    quat = np.asarray(quat, float)
    return RobotState(q_rad=np.asarray(q, float), dq_rad_s=np.asarray(dq, float), tau_nm=np.asarray(tau, float),
                      tip_position_m=np.asarray(tip, float), tip_quat_wxyz=quat / np.linalg.norm(quat),
                      contacts=contacts, stamp_s=stamp, seq=seq)


states = st.builds(
    _state, st.lists(finite, min_size=7, max_size=7), st.lists(finite, min_size=7, max_size=7),
    st.lists(finite, min_size=7, max_size=7), st.lists(finite, min_size=3, max_size=3),
    st.lists(st.floats(0.1, 1.0), min_size=4, max_size=4), st.lists(labels, max_size=20),
    st.floats(0.0, 1e9), st.integers(0, 2**64 - 1))


def _agrees(data: bytes) -> bool:
    """The fast decoder either declines (writing nothing) or gives what the codec gives; True when it accepted."""
    q, dq = np.full(7, -7.0), np.full(7, -7.0)
    reader = fasttick.StateReader(q, dq)
    r = reader.read(data)
    if r == fasttick.DECLINED:
        assert (q == -7.0).all() and (dq == -7.0).all()
        return False
    assert r == fasttick.NEW
    ref = RobotState.decode(data)  # must not raise: the fast path accepted it
    np.testing.assert_array_equal(q, ref.q_rad)
    np.testing.assert_array_equal(dq, ref.dq_rad_s)
    assert (reader.stamp_s, reader.seq) == (ref.stamp_s, ref.seq)
    # the same seq again is seen, not taken; another seq is new
    q.fill(-7.0)
    assert reader.read(data) == fasttick.SEEN and (q == -7.0).all()
    reader.taken(ref.seq + 1 if ref.seq < 2**64 - 1 else 0)
    assert reader.read(data) == fasttick.NEW
    return True


@SETTINGS
@given(states)
def test_the_fast_decoder_reads_real_states_as_the_codec_does(state):
    data = state.encode()
    accepted = _agrees(data)
    simple = all(c.isascii() and c.isprintable() and len(c) < 32 for c in state.contacts) and len(state.contacts) < 16
    assert accepted == simple  # it declines only the rare forms it leaves to the codec


@SETTINGS
@given(states, st.data())
def test_the_fast_decoder_accepts_nothing_the_codec_refuses(state, data):
    raw = bytearray(state.encode())
    for _ in range(data.draw(st.integers(1, 3))):
        how = data.draw(st.sampled_from(["flip", "truncate", "insert", "delete"]))
        i = data.draw(st.integers(0, len(raw) - 1))
        if how == "flip":
            raw[i] = data.draw(st.integers(0, 255))
        elif how == "truncate":
            del raw[i:]
        elif how == "insert":
            raw.insert(i, data.draw(st.integers(0, 255)))
        elif len(raw) > 1:
            del raw[i]
        if not raw:
            raw = bytearray(b"\xc0")
    _agrees(bytes(raw))


def test_the_fast_decoder_declines_foreign_encodings_of_valid_states():
    state = _state(HOME, np.zeros(7), np.zeros(7), np.zeros(3), [1, 0, 0, 0], ["fork"], 1.5, 300)
    fields = msgpack.unpackb(state.encode())
    assert _agrees(state.encode())
    reordered = msgpack.packb(dict(reversed(list(fields.items()))))
    assert RobotState.decode(reordered) == state and not _agrees(reordered)
    long_seq = state.encode()[:-3] + b"\xcf" + (300).to_bytes(8, "big")
    assert RobotState.decode(long_seq).seq == 300 and not _agrees(long_seq)
    f32 = msgpack.packb(fields, use_single_float=True)
    assert not _agrees(f32)
    assert not _agrees(state.encode() + b"\x00")  # trailing bytes
    with pytest.raises(ProtoError):
        RobotState.decode(state.encode() + b"\x00")
    # non-finite values and an unnormalised quaternion are refused by both
    for name, value in (("q_rad", [float("nan")] * 7), ("tip_quat_wxyz", [1.0, 0.1, 0.0, 0.0]),
                        ("stamp_s", -1.0)):
        bad = msgpack.packb({**fields, name: value})
        assert fasttick.StateReader(np.zeros(7), np.zeros(7)).read(bad) == fasttick.DECLINED
        with pytest.raises(ProtoError):
            RobotState.decode(bad)


@pytest.mark.parametrize("seq", [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**64 - 1])
def test_the_effort_encoder_writes_the_codecs_bytes(seq):
    rng = np.random.default_rng(seq % 1000)
    for stamp in (0.0, 1e-9, 123.456, 1e9):
        tau = rng.normal(size=7) * 30
        tau[0] = -0.0
        ref = RobotEffort(tau_nm=tau, stamp_s=stamp, seq=seq).encode()
        assert fasttick.EffortEncoder(tau).encode(stamp, seq) == ref


def test_pinocchio_fills_both_triangles_of_the_inertia_the_kernel_reads():
    dyn = ArmDynamics()
    for q in np.random.default_rng(0).uniform(-2, 2, size=(20, 7)):
        dyn.update(q)
        np.testing.assert_array_equal(dyn.inertia, dyn.inertia.T)
        assert np.abs(np.tril(dyn.inertia, -1)).max() > 0


def _scenario(native: bool):
    """Tracking with waypoint crossings, a preemption, arrival, a disturbance beyond the path tolerance, a
    state fault and its recovery: (efforts, modes, native ticks, ticks)."""
    settings_ = RtControllerSettings(clock="lockstep", native_tick=native)
    with LockstepRig(settings_) as rig:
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
        return r["tau_nm"], list(r["mode"]), rig.core.native_ticks, rig.core.ticks


def test_the_c_tick_gives_the_numpy_ticks_efforts_and_modes():
    tau_c, modes_c, native_c, ticks_c = _scenario(native=True)
    tau_np, modes_np, native_np, ticks_np = _scenario(native=False)
    assert modes_c == modes_np and ticks_c == ticks_np
    assert {TRACKING, HOLD, FAULT} <= set(modes_c)
    assert native_np == 0 and native_c > 0.9 * ticks_c
    np.testing.assert_allclose(tau_c, tau_np, rtol=0, atol=1e-9)
