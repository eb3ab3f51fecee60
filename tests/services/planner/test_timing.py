"""The planner's time law: limits sampled at 1 kHz, monotone in the request, honoured requests, near-optimal."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.interpolate import CubicSpline

from curvvae.robot import GEN3_LIMITS, HOME_Q_RAD
from services.planner.timing import JointPath, RequestedTiming, TimingConfig, TimingError, time_path

from .timing_reference import ruckig_duration, toppra_duration

V_MAX = np.array(GEN3_LIMITS.velocity_rad_s)
A_MAX = np.array(GEN3_LIMITS.acceleration_rad_s2)
HOME = np.array(HOME_Q_RAD)
CONFIG = TimingConfig()
REQUESTS_S = (0.5, 1.0, 2.0, 4.0, 6.4, 10.0, 20.0)


def smooth_path(seed: int, n: int = 60, amplitude: float = 0.6) -> np.ndarray:
    """n joint waypoints of a smooth motion from HOME (a few sines per joint)."""
    rng = np.random.default_rng(seed)
    u = np.linspace(0.0, 1.0, n + 1)[1:, None]
    freq, phase = rng.uniform(0.5, 2.0, (1, 7)), rng.uniform(0, math.pi, (1, 7))
    return HOME + amplitude * rng.uniform(-1, 1, (1, 7)) * (np.sin(2 * math.pi * freq * u + phase) - np.sin(phase))


def rough_path(seed: int, n: int) -> np.ndarray:
    """A random walk of n joint waypoints from HOME: corners everywhere."""
    rng = np.random.default_rng(seed)
    return HOME + np.cumsum(rng.uniform(-0.04, 0.04, (n, 7)), axis=0)


def sampled_limits(timing, hz: float = 1000.0) -> tuple[float, float, float]:
    """Largest velocity, acceleration and jerk over the limits, from positions sampled at hz (finite differences)."""
    dt = 1.0 / hz
    tau = np.arange(0.0, timing.trajectory.duration_s + dt / 2, dt)
    q = timing.trajectory.sample(tau)[0]
    v, a, j = np.diff(q, 1, axis=0) / dt, np.diff(q, 2, axis=0) / dt ** 2, np.diff(q, 3, axis=0) / dt ** 3
    return (float((np.abs(v) / (CONFIG.speed_fraction * V_MAX)).max()), float((np.abs(a) / A_MAX).max()),
            float(np.abs(j).max() / CONFIG.jerk_rad_s3))


def test_the_joint_path_is_the_natural_cubic_spline_through_the_waypoints():
    q = rough_path(1, 30)
    path = JointPath(q)
    reference = CubicSpline(path.knots, q, bc_type="natural")
    s = np.linspace(0.0, path.length, 997)
    for order, got in enumerate(path.derivatives(s)):
        assert np.abs(got - reference(s, order)).max() <= 1e-9 * max(1.0, np.abs(reference(s, order)).max())
    assert np.allclose(path.derivatives(path.knots, (0,))[0], q, atol=1e-12)


def test_the_segment_bounds_hold_the_path_s_derivatives_and_are_reached():
    path = JointPath(rough_path(2, 25))
    bounds = path.segment_bounds()
    for k in range(len(path.h)):
        s = np.linspace(path.knots[k], path.knots[k + 1], 2001)[:-1]  # the next knot belongs to the next segment
        for got, bound in zip(path.derivatives(s, (1, 2, 3)), bounds):
            peak = np.abs(got).max(axis=0)
            assert (peak <= bound[k] * (1 + 1e-9) + 1e-12).all() and (peak >= bound[k] * (1 - 1e-2) - 1e-9).all()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(2, 80), rough=st.booleans(),
       request=st.one_of(st.none(), st.floats(0.05, 30.0)))
def test_sampled_at_1_khz_no_joint_passes_its_velocity_acceleration_or_jerk_limit(seed, n, rough, request):
    q = rough_path(seed, n) if rough else smooth_path(seed, n)
    requested = None if request is None or n < 3 else RequestedTiming(1, np.full(n - 2, request / (n - 2)))
    timing = time_path(HOME, q, V_MAX, A_MAX, CONFIG, requested)
    r_v, r_a, r_j = sampled_limits(timing)
    assert r_v <= 1.0 and r_a <= 1.0 and r_j <= 1.0, (r_v, r_a, r_j)
    # the waypoints are reached at their times, strictly in order, and the motion ends at rest on the last
    assert timing.time_to_goal_s[0] > 0 and (np.diff(timing.time_to_goal_s) > 0).all()
    at = timing.trajectory.sample(timing.time_to_goal_s)
    assert np.abs(at[0] - q).max() <= 1e-6
    assert np.abs(at[1][-1]).max() <= 1e-9 and np.abs(at[2][-1]).max() <= 1e-9


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(20, 80), rough=st.booleans(), split=st.floats(0.1, 0.6))
def test_a_shorter_request_never_gives_a_longer_motion(seed, n, rough, split):
    q = rough_path(seed, n) if rough else smooth_path(seed, n)
    first = int(split * n)
    shape = np.random.default_rng(seed).uniform(0.5, 1.5, n - 1 - first)  # an uneven learned pace
    durations = [time_path(HOME, q, V_MAX, A_MAX, CONFIG, RequestedTiming(first, shape / shape.sum() * T))
                 .time_to_goal_s[-1] for T in REQUESTS_S]
    fastest = time_path(HOME, q, V_MAX, A_MAX, CONFIG).time_to_goal_s[-1]
    assert fastest <= durations[0] + 1e-9 and all(b >= a - 1e-9 for a, b in zip(durations, durations[1:])), \
        (fastest, durations)


@pytest.mark.parametrize("seed", range(4))
def test_a_request_the_limits_allow_is_honoured_within_2_percent(seed):
    q = smooth_path(seed, 80, amplitude=0.3)
    first, T = 16, 6.4
    timing = time_path(HOME, q, V_MAX, A_MAX, CONFIG, RequestedTiming(first, np.full(len(q) - 1 - first,
                                                                                     T / (len(q) - 1 - first))))
    learned = timing.time_to_goal_s[-1] - timing.time_to_goal_s[first]
    assert timing.requested_met and learned == pytest.approx(T, rel=0.02)
    # and it follows the requested pace along the way, not only in total (a little faster, to make up for
    # stopping at the end)
    half = first + (len(q) - 1 - first) // 2
    assert T / 2 * 0.95 <= timing.time_to_goal_s[half] - timing.time_to_goal_s[first] <= T / 2 * 1.01


@pytest.mark.parametrize("seed", range(4))
def test_the_fastest_timing_is_within_a_quarter_of_the_time_optimal_one_of_the_same_path(seed):
    q = smooth_path(seed, 60)
    timing = time_path(HOME, q, V_MAX, A_MAX, CONFIG)
    optimum = toppra_duration(timing.trajectory.path, CONFIG.speed_fraction * V_MAX, A_MAX)
    assert optimum <= timing.time_to_goal_s[-1] <= 1.25 * optimum


@pytest.mark.parametrize("move, within", [([0.8, 0, 0, 0, 0, 0, 0], 1.25), ([0.3, -0.2, 0.1, 0.4, -0.6, 0.2, 0.9], 1.25),
                                          # a tiny move is mostly the filter's window
                                          ([0.02, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0], 1.6)])
def test_a_straight_move_takes_no_less_than_ruckig_s_optimum_and_not_much_more(move, within):
    q1 = HOME + np.array(move)
    q = HOME + np.linspace(0.0, 1.0, 21)[1:, None] * np.array(move)  # waypoints along the line
    timing = time_path(HOME, q, V_MAX, A_MAX, CONFIG)
    best = ruckig_duration(HOME, q1, CONFIG.speed_fraction * V_MAX, A_MAX, CONFIG.jerk_rad_s3)
    assert best * (1 - 1e-3) <= timing.time_to_goal_s[-1] <= within * best


def test_coincident_waypoints_keep_strictly_increasing_times():
    q = smooth_path(3, 20)
    q = np.insert(q, 7, q[6], axis=0)  # waypoint 7 repeats waypoint 6
    for requested in (None, RequestedTiming(2, np.full(len(q) - 3, 0.2))):
        timing = time_path(HOME, q, V_MAX, A_MAX, CONFIG, requested)
        assert (np.diff(timing.time_to_goal_s) > 0).all()
        assert timing.time_to_goal_s[7] - timing.time_to_goal_s[6] < 1e-5


def test_bad_input_is_a_timing_error_naming_it():
    q = smooth_path(0, 10)
    with pytest.raises(TimingError, match="do not fit"):
        time_path(HOME, q, V_MAX, A_MAX, CONFIG, RequestedTiming(5, np.full(9, 0.1)))
    with pytest.raises(TimingError, match="do not fit"):
        time_path(HOME, q, V_MAX, A_MAX, CONFIG, RequestedTiming(0, np.array([0.1, -0.1])))
    with pytest.raises(TimingError, match="do not move"):
        time_path(HOME, np.repeat(HOME[None], 3, axis=0), V_MAX, A_MAX, CONFIG)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(2, 60), rough=st.booleans(),
       request=st.one_of(st.none(), st.floats(0.05, 20.0)))
def test_the_law_never_goes_back_and_runs_the_whole_path_rest_to_rest(seed, n, rough, request):
    q = rough_path(seed, n) if rough else smooth_path(seed, n)
    requested = None if request is None or n < 3 else RequestedTiming(1, np.full(n - 2, request / (n - 2)))
    timing = time_path(HOME, q, V_MAX, A_MAX, CONFIG, requested)
    law, length = timing.trajectory.law, timing.trajectory.path.length
    tau = np.linspace(0.0, law.duration_s, 4001)
    s, sd = law.derivatives(tau)[:2]
    assert np.all(sd >= -1e-12) and np.all(np.diff(s) >= -1e-12 * length)  # monotone in time
    assert abs(s[0]) <= 1e-12 * length and abs(s[-1] - length) <= 1e-9 * length
    assert abs(sd[0]) <= 1e-12 and abs(sd[-1]) <= 1e-12  # from rest, to rest
