import numpy as np

from curvvae.data.geometry import (
    canonical_hemisphere, euler_zyx_to_quat, quat_angle, quat_from_axis_angle, quat_multiply,
    quat_normalize, quat_slerp, quat_to_euler_zyx, quat_to_matrix, rotate,
)

RNG = np.random.default_rng(1234)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_euler_zyx_matches_rz_ry_rx_product():
    for e in RNG.uniform(-3, 3, (50, 3)) * np.array([1, 0.5, 1]):
        expected = _rz(e[2]) @ _ry(e[1]) @ _rx(e[0])
        np.testing.assert_allclose(quat_to_matrix(euler_zyx_to_quat(e)), expected, atol=1e-12)


def test_euler_round_trip_away_from_gimbal_lock():
    e = RNG.uniform(-3, 3, (200, 3)) * np.array([1, 0.45, 1])
    np.testing.assert_allclose(quat_to_euler_zyx(euler_zyx_to_quat(e)), e, atol=1e-9)


def test_multiply_composes_rotations_and_rotate_matches_matrix():
    a, b = quat_normalize(RNG.normal(size=(20, 4))), quat_normalize(RNG.normal(size=(20, 4)))
    v = RNG.normal(size=(20, 3))
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12)
    np.testing.assert_allclose(rotate(a, v), np.einsum("nij,nj->ni", quat_to_matrix(a), v), atol=1e-12)


def test_canonical_hemisphere_makes_signs_agree_without_changing_rotations():
    q = quat_normalize(np.array([1.0, 0.1, 0.0, 0.0]) + RNG.normal(0, 0.2, (30, 4)))
    flipped = q * RNG.choice([-1.0, 1.0], (30, 1))
    out = canonical_hemisphere(flipped)
    assert np.all(out @ out[0] > 0)
    np.testing.assert_allclose(quat_angle(out, q), 0.0, atol=1e-6)
    ref = np.array([0.0, 0.0, 0.0, 1.0])
    assert np.all(canonical_hemisphere(flipped, ref) @ ref >= 0)


def test_angle_and_slerp():
    a = quat_from_axis_angle([0, 0, 1], 0.0)
    b = quat_from_axis_angle([0, 0, 1], 1.0)
    np.testing.assert_allclose(quat_angle(a, -b), 1.0, atol=1e-9)
    np.testing.assert_allclose(quat_angle(quat_slerp(a, b, 0.25), a), 0.25, atol=1e-9)
