"""The tick at the byte level: which states count, the two clocks, garbage, re-sends, the effort message."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from curvvae_proto.messages import RobotEffort, RobotState
from services.rt_controller.config import RtControllerSettings
from services.rt_controller.core import FAULT, HOLD, IDLE
from services.rt_controller.main import build_loop

from .rig import HOME


def _state(seq: int, stamp_s: float, q=HOME, dq=None) -> bytes:
    return RobotState(q_rad=np.asarray(q, float), dq_rad_s=np.zeros(7) if dq is None else dq, tau_nm=np.zeros(7),
                      tip_position_m=np.array([0.5, 0.0, 0.25]), tip_quat_wxyz=np.array([0.0, 1.0, 0.0, 0.0]),
                      contacts=[], stamp_s=stamp_s, seq=seq).encode()


def _raw_state(**override) -> bytes:
    """A RobotState map built by hand, so it can carry what the codec refuses to build."""
    fields = RobotState.decode(_state(7, 1.0)).to_dict()
    fields.update(override)
    return msgpack.packb({"schema_version": 1, **fields})


GARBAGE = {
    "not_msgpack": b"\xc1\xff garbage",
    "non_finite": _raw_state(q_rad=[float("nan")] + list(HOME[1:])),
    "shape": _raw_state(q_rad=list(HOME[:6])),
    "unknown_field": _raw_state(extra=1),
    "schema_version": msgpack.packb({"schema_version": 99}),
    "empty": b"",
}


def _loop(clock="realtime", **settings):
    loop, _ = build_loop(RtControllerSettings(clock=clock, **settings))
    return loop


def test_garbage_on_robot_state_changes_nothing_and_is_counted_by_reason():
    fed, quiet = _loop(), _loop()  # the same controller; garbage arrives only at `fed`, between good states
    t, seq = 100.0, 0
    for loop in (fed, quiet):
        loop.step(t, _state(seq, t))
    for payload in list(GARBAGE.values()) * 2:
        t += 0.002
        assert fed.step(t, payload) == quiet.step(t, None)  # bit for bit the same effort
        t, seq = t + 0.002, seq + 1
        assert fed.step(t, _state(seq, t)) == quiet.step(t, _state(seq, t))
    assert fed.bad_states == {"not_msgpack": 4, "non_finite": 2, "shape": 2, "unknown_field": 2, "schema_version": 2}
    assert "RobotState.q_rad" in fed.bad_state_errors["non_finite"]
    assert fed.states == quiet.states == 13 and fed.core.mode == quiet.core.mode == IDLE


def test_realtime_a_state_older_than_ten_ms_faults_on_the_next_tick_and_repeats_do_not_count():
    loop = _loop()
    t = 50.0
    assert loop.step(t, None) is None  # nothing to hold before the first state
    loop.step(t, _state(0, t))
    ages = []
    while loop.core.mode != FAULT:
        t += 0.002
        loop.step(t, _state(0, t))  # the same seq again: not a new state
        ages.append(round(t - 50.0, 6))
    assert ages[-1] == pytest.approx(0.010)  # the first tick at or past the 10 ms timeout
    assert loop.states == 1 and loop.core.stale_faults == 1
    t += 0.002
    loop.step(t, _state(1, t))
    assert loop.core.mode == HOLD and loop.core.reason_code == "state_restored"


def test_the_effort_message_counts_from_zero_and_carries_the_ticks_control_time():
    loop = _loop()
    efforts = [RobotEffort.decode(loop.step(10.0 + k * 0.002, _state(k, 99.0))) for k in range(3)]
    assert [e.seq for e in efforts] == [0, 1, 2]
    assert [e.stamp_s for e in efforts] == pytest.approx([10.0, 10.002, 10.004])
    assert np.all(np.abs(efforts[0].tau_nm) <= 39.0)


def test_lockstep_ticks_once_per_new_state_on_the_states_own_clock():
    loop = _loop("lockstep")
    out = [loop.step(1000.0 + k * 1e-4, _state(k, 0.002 * k)) for k in range(5)]
    assert all(o is not None for o in out) and loop.efforts == 5
    assert [RobotEffort.decode(o).stamp_s for o in out] == pytest.approx([0.0, 0.002, 0.004, 0.006, 0.008])
    # between states the adapter polls with nothing new: nothing is sent
    assert loop.step(1000.001, None) is None
    # a restarted sim: seq and simulated time start again at 0; that is a new state, and the controller's
    # own time keeps running forward by one period
    restarted = loop.step(1000.002, _state(0, 0.0))
    assert restarted is not None and RobotEffort.decode(restarted).stamp_s == pytest.approx(0.010)


def test_lockstep_answers_a_republished_state_by_resending_the_last_effort_but_not_at_once():
    loop = _loop("lockstep", lockstep_resend_s=0.03)
    first = loop.step(1.0, _state(0, 0.0))
    assert loop.step(1.001, _state(0, 0.0)) is None  # a duplicate right away: our effort is on its way
    again = loop.step(1.05, _state(0, 0.0))  # the idle sim re-published after 50 ms: our effort was lost
    assert again == first and loop.resends == 1 and loop.efforts == 1
    assert loop.step(1.06, _state(0, 0.0)) is None  # at most once per resend interval


def test_lockstep_without_new_states_faults_on_the_wall_clock_with_exactly_one_safe_hold_effort():
    loop = _loop("lockstep", lockstep_stale_timeout_s=0.5)
    loop.step(1.0, _state(0, 0.0))
    sent = [loop.step(1.0 + k * 0.01, None) for k in range(1, 100)]  # ~1 s of polling, nothing arrives
    faults = [o for o in sent if o is not None]
    assert len(faults) == 1 and loop.core.mode == FAULT
    assert sent.index(faults[0]) == 49  # at 0.5 s
    tau = RobotEffort.decode(faults[0]).tau_nm
    loop.core.dynamics.update(HOME)
    np.testing.assert_allclose(tau, loop.core.dynamics.gravity_nm)
    assert loop.step(2.0, _state(1, 0.002)) is not None and loop.core.mode == HOLD


def test_the_status_board_gives_the_reader_a_consistent_copy():
    loop = _loop()
    loop.step(5.0, _state(0, 5.0))
    status = loop.board.read()
    assert status.mode == IDLE and status.have_state and status.ticks == 1
    np.testing.assert_allclose(status.q_cmd_rad, HOME)
    status.q_cmd_rad[:] = math.nan  # the copy is the reader's own
    assert np.isfinite(loop.board.read().q_cmd_rad).all()
