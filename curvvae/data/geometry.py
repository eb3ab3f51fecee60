"""Quaternion and rotation helpers for demonstration data (numpy only).

Convention everywhere: quaternions are (w, x, y, z), Hamilton product, unit
length, acting on column vectors as v' = q v q*. Euler angles are the dataset's
ZYX convention: R = Rz(O_z) @ Ry(O_y) @ Rx(O_x), stored as (O_x, O_y, O_z).
Every function is vectorised over leading axes (shape (..., 4) / (..., 3)).

This module is pure math: it never reads files, never logs and never mutates
its inputs.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a*b (apply b first, then a)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_from_axis_angle(axis: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Rotation of angle_rad about axis (normalised here); broadcasts."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), _EPS)
    half = 0.5 * np.asarray(angle_rad, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def euler_zyx_to_quat(euler_rad: np.ndarray) -> np.ndarray:
    """(O_x, O_y, O_z) with R = Rz(O_z) Ry(O_y) Rx(O_x)  ->  (w, x, y, z)."""
    e = np.asarray(euler_rad, dtype=np.float64)
    hx, hy, hz = np.moveaxis(0.5 * e, -1, 0)
    cx, sx = np.cos(hx), np.sin(hx)
    cy, sy = np.cos(hy), np.sin(hy)
    cz, sz = np.cos(hz), np.sin(hz)
    # Closed form of qz * qy * qx.
    return np.stack(
        [
            cz * cy * cx + sz * sy * sx,
            cz * cy * sx - sz * sy * cx,
            cz * sy * cx + sz * cy * sx,
            sz * cy * cx - cz * sy * sx,
        ],
        axis=-1,
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> (..., 3, 3) rotation matrices (q is normalised first)."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    m = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(m.shape[:-1] + (3, 3))


def quat_to_euler_zyx(q: np.ndarray) -> np.ndarray:
    """Inverse of euler_zyx_to_quat: (..., 4) -> (O_x, O_y, O_z) in (-pi, pi], O_y in [-pi/2, pi/2]."""
    r = quat_to_matrix(q)
    o_z = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    o_y = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    o_x = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    return np.stack([o_x, o_y, o_z], axis=-1)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by quaternions q (..., 4); broadcasts."""
    q = quat_normalize(q)
    v = np.asarray(v, dtype=np.float64)
    w = q[..., :1]
    u = q[..., 1:]
    # v' = v + 2w (u x v) + 2 u x (u x v): cheaper than building matrices.
    uv = np.cross(u, v)
    return v + 2.0 * w * uv + 2.0 * np.cross(u, uv)


def canonical_hemisphere(q: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Flip signs so every quaternion has a non-negative dot product with `reference`.

    q and -q are the same rotation; models need one of the two. Without a
    reference, the principal axis of the set (largest eigenvector of sum q q^T,
    sign chosen so its largest-magnitude component is positive) is used, which
    is stable for any set that does not span more than a half turn.
    """
    q = np.asarray(q, dtype=np.float64)
    if reference is None:
        flat = q.reshape(-1, 4)
        _, vecs = np.linalg.eigh(flat.T @ flat)
        reference = vecs[:, -1]
        reference = reference * np.sign(reference[np.argmax(np.abs(reference))])
    dots = np.sum(q * np.asarray(reference, dtype=np.float64), axis=-1, keepdims=True)
    return np.where(dots < 0.0, -q, q)


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle (rad, in [0, pi]) between orientations a and b; sign-invariant."""
    d = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def quat_slerp(a: np.ndarray, b: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical interpolation a -> b at fraction s (broadcasts); takes the short way."""
    a = quat_normalize(a)
    b = quat_normalize(b)
    s = np.asarray(s, dtype=np.float64)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-6
    # Nearly equal orientations: linear blend is exact to first order and avoids 0/0.
    safe = np.where(small, 1.0, sin_t)
    wa = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    wb = np.where(small, s, np.sin(s * theta) / safe)
    return quat_normalize(wa * a + wb * b)
