"""Trajectory intake, the single-slot mailbox, reject labels and the reject-event rate limit."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from curvvae.robot.gen3 import GEN3_LIMITS
from curvvae_proto.messages import JointTrajectory
from services.rt_controller.inputs import Mailbox, Refusal, TrajectoryIntake
from services.rt_controller.interpolation import PreparedTrajectory

from .rig import HOME, sine_trajectory


def _raw_trajectory(q, t, trajectory_id="raw") -> bytes:
    """A JointTrajectory on the wire, built by hand so it can carry what the codec refuses to build."""
    q, t = np.asarray(q, "<f8"), np.asarray(t, "<f8")
    arr = lambda a: {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}  # noqa: E731
    return msgpack.packb({"schema_version": 1, "trajectory_id": trajectory_id, "q_rad": arr(q),
                          "time_to_goal_s": arr(t), "stamp_s": 0.0, "seq": 0})


def test_an_accepted_trajectory_lands_in_the_mailbox_ready_for_the_loop():
    box = Mailbox()
    out = TrajectoryIntake(GEN3_LIMITS, box).receive(sine_trajectory().encode())
    assert isinstance(out, PreparedTrajectory) and out.n_waypoints == 64
    assert box.take() is out and box.take() is None


def test_the_mailbox_keeps_only_the_latest():
    box = Mailbox()
    for i in range(5):
        box.put(i)
    assert box.take() == 4 and box.take() is None


@pytest.mark.parametrize("payload,reason", [
    (b"\x00\x01garbage", "not_msgpack"),
    (b"", "not_msgpack"),
    (_raw_trajectory(np.full((2, 7), np.nan), [0.1, 0.2]), "non_finite"),
    (_raw_trajectory(np.zeros((2, 6)), [0.1, 0.2]), "shape"),
    (_raw_trajectory(np.zeros((2, 7)), [0.2, 0.1]), "value"),  # times not increasing
])
def test_undecodable_trajectories_are_refused_with_a_reason_and_never_reach_the_loop(payload, reason):
    box = Mailbox()
    out = TrajectoryIntake(GEN3_LIMITS, box).receive(payload)
    assert isinstance(out, Refusal) and out.code == "bad_trajectory" and out.reason == reason
    assert "JointTrajectory" in out.message and box.take() is None


def test_a_trajectory_beyond_a_limit_is_refused_naming_waypoint_joint_value_and_limit():
    q = np.tile(HOME, (10, 1))
    q[7, 3] = -2.9  # joint_4 lower limit -2.66
    box = Mailbox()
    msg = JointTrajectory(trajectory_id="bad", q_rad=q, time_to_goal_s=np.arange(1, 11) * 10.0, stamp_s=0, seq=0)
    out = TrajectoryIntake(GEN3_LIMITS, box).receive(msg.encode())
    assert isinstance(out, Refusal) and out.code == "refused_position_limit"
    assert out.message == ("trajectory 'bad' refused: waypoint 7 joint_4 position -2.9 rad is below the lower limit "
                           "-2.66 rad; current motion or hold unchanged")
    assert out.details == {"trajectory_id": "bad", "code": "position_limit", "joint": "joint_4",
                           "quantity": "position", "value": -2.9, "limit": -2.66, "unit": "rad", "waypoint": 7,
                           "bound": "lower"}
    assert box.take() is None
