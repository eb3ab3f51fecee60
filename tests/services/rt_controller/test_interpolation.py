"""The paper's reference: linear from the measured angles to each waypoint, arriving at its time-to-goal.

Each test runs on the C tick and on the numpy statement of the law (oracle.py)."""

from __future__ import annotations

import numpy as np
import pytest

from services.rt_controller.interpolation import PreparedTrajectory, WaypointFollower
from services.rt_controller.kernel import Kernel

from .oracle import LawKernel

DT = 0.002


@pytest.fixture(params=[Kernel, LawKernel], ids=["c", "law"])
def follower(request):
    return lambda: WaypointFollower(request.param())


def _traj(q, t, name="t") -> PreparedTrajectory:
    return PreparedTrajectory(name, np.asarray(q, float), np.asarray(t, float))


def _sample(f: WaypointFollower, t: float, q_actual):
    k = f._k
    k.q[:] = q_actual
    done = f.sample(t)
    return done, k.q_ref.copy(), k.dq_ref.copy()


def _start(f: WaypointFollower, traj, t: float, q_actual) -> None:
    f._k.q[:] = q_actual
    f.start(traj, t)


def test_first_segment_runs_linearly_from_the_measured_angles_to_waypoint_zero(follower):
    q_actual = np.full(7, 0.1)
    traj = _traj([np.full(7, 0.5)], [2.0])
    f = follower()
    _start(f, traj, 10.0, q_actual)  # started at control time 10 s: time_to_goal counts from there
    for t_rel, frac in ((0.0, 0.0), (0.5, 0.25), (1.0, 0.5), (1.999, 0.9995)):
        done, q_ref, dq_ref = _sample(f, 10.0 + t_rel, q_actual + 0.01)  # where the arm is mid-segment is irrelevant
        assert not done
        np.testing.assert_allclose(q_ref, 0.1 + 0.4 * frac, atol=1e-12)
        np.testing.assert_allclose(dq_ref, 0.2, atol=1e-12)
    done, q_ref, dq_ref = _sample(f, 12.0, q_actual)
    assert done and np.allclose(q_ref, 0.5) and not dq_ref.any()


def test_each_new_segment_starts_from_where_the_arm_actually_is(follower):
    traj = _traj([np.full(7, 1.0), np.full(7, 2.0)], [1.0, 2.0])
    f = follower()
    _start(f, traj, 0.0, np.zeros(7))
    lagging = np.full(7, 0.9)  # 0.1 rad short of waypoint 0 when its time comes
    done, q_ref, dq_ref = _sample(f, 1.0, lagging)
    assert not done and f.rebased and f.index == 1
    np.testing.assert_allclose(q_ref, 0.9)  # the new segment starts at the measured angle ...
    np.testing.assert_allclose(dq_ref, 1.1)  # ... and must cover 1.1 rad in the remaining 1 s
    np.testing.assert_allclose(f.jump, -0.1)  # the reference jumped from waypoint 0 down to the arm
    _, q_ref, _ = _sample(f, 1.5, np.full(7, 1.2))
    np.testing.assert_allclose(q_ref, 0.9 + 0.55)
    assert not f.rebased  # mid-segment the start stays put


def test_waypoints_whose_time_passed_between_ticks_are_skipped(follower):
    t = np.arange(1, 11) * 0.0002  # ten waypoints inside one 2 ms tick, then a later one
    q = np.linspace(0.01, 0.1, 10)[:, None] * np.ones(7)
    traj = _traj(np.vstack([q, np.full((1, 7), 0.2)]), np.concatenate([t, [0.1]]))
    f = follower()
    _start(f, traj, 0.0, np.zeros(7))
    _, _, _ = _sample(f, 0.0, np.zeros(7))
    done, q_ref, dq_ref = _sample(f, DT, np.full(7, 0.02))
    assert not done and f.index == 10  # heading for the last waypoint directly
    np.testing.assert_allclose(dq_ref, (0.2 - 0.02) / (0.1 - DT))
    np.testing.assert_allclose(q_ref, 0.02)


def test_after_the_last_waypoint_the_reference_stays_there_and_progress_is_one(follower):
    traj = _traj([np.full(7, 0.3), np.full(7, -0.2)], [0.5, 1.0])
    f = follower()
    _start(f, traj, 3.0, np.zeros(7))
    _sample(f, 3.0, np.zeros(7))
    assert f.progress == 0.0
    _sample(f, 3.5, np.zeros(7))
    assert f.progress == pytest.approx(0.5)
    done, q_ref, dq_ref = _sample(f, 4.2, np.full(7, 7.0))
    assert done and np.allclose(q_ref, -0.2) and not dq_ref.any()
    _sample(f, 9.0, np.zeros(7))
    assert f.progress == 1.0
    f.hold(np.full(7, 0.25))
    done, q_ref, _ = _sample(f, 10.0, np.zeros(7))
    assert done and np.allclose(q_ref, 0.25)


def test_random_trajectories_hit_every_waypoint_at_its_time_when_the_arm_follows_exactly(follower):
    """Seeded property test: with the arm exactly on its reference, the reference passes through every
    waypoint at its time, moves linearly inside a segment, and its slope is the segment's."""
    rng = np.random.default_rng(42)
    for _ in range(25):
        n = int(rng.integers(1, 12))
        times = np.cumsum(rng.uniform(0.01, 0.3, n))
        q = rng.uniform(-2, 2, (n, 7))
        q0 = rng.uniform(-2, 2, 7)
        traj = _traj(q, times)
        f = follower()
        t0 = float(rng.uniform(0, 100))
        _start(f, traj, t0, q0)
        q_arm = q0.copy()
        for k in range(int(np.ceil(times[-1] / DT)) + 2):
            t = t0 + k * DT
            done, q_ref, dq_ref = _sample(f, t, q_arm)
            if not done:  # on the line toward waypoint i that arrives at its time
                i = f.index
                assert np.abs(q_ref + dq_ref * (t0 + times[i] - t) - q[i]).max() < 1e-9
            q_arm = q_ref.copy()  # a perfect arm
        assert done
        np.testing.assert_allclose(q_arm, q[-1], atol=1e-9)


def test_a_prepared_trajectory_is_read_only_and_checked():
    q = np.zeros((2, 7))
    traj = _traj(q, [0.1, 0.2])
    q[0, 0] = 5.0  # the caller's array changes: the prepared copy does not
    assert traj.q_rad[0, 0] == 0.0 and not traj.q_rad.flags.writeable
    assert traj.n_waypoints == 2 and traj.duration_s == pytest.approx(0.2)
    with pytest.raises(ValueError, match="strictly increasing"):
        _traj(np.zeros((2, 7)), [0.2, 0.2])
    with pytest.raises(ValueError, match="shape"):
        _traj(np.zeros((2, 6)), [0.1, 0.2])
    with pytest.raises(ValueError, match="finite"):
        _traj(np.full((1, 7), np.nan), [0.1])
