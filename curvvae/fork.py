"""Fork geometry of decoded poses: the start pose, where the prongs point, and whether they are level.

Frames: the world is the demonstrations' robot-style frame (X forward, Y left,
Z up, table at Z = 0); the fork frame has +z along the prongs
(food_dataset.md, step 1). Quantities, all in degrees:

  tilt        angle between the prongs (+z of the fork frame) and straight down
  azimuth     heading of the prongs' horizontal part, atan2(p_y, p_x): the
              direction the fork leans toward, i.e. the side it approaches from
  prong line  elevation of the line the prongs spread along above the
              horizontal; 0 means no prong is lower than the others

Which fork-frame direction the prongs spread along is not recorded in the
dataset (the fork frame comes from a motion-capture marker; only its +z is
tied to the fork). We take the axis that the demonstrators keep level: the
unit vector u perpendicular to +z minimising the sum over start poses of
(R u)_z^2, R the fork's orientation (`level_axis`). For a model, the start poses
are those it decodes from its training latents' Gaussian (`model_prong_axis`).
On the synthetic data this is the fork frame's (x - y)/sqrt(2) diagonal to
about a degree; on other data it adapts, and every search or plot can be given
an explicit axis instead.

Pure numpy on top of `LatentModel.decode`; never reads or writes files.
"""

from __future__ import annotations

import math

import numpy as np

from curvvae.data.geometry import quat_to_matrix
from curvvae.model import LatentModel

EZ = np.array([0.0, 0.0, 1.0])
AXIS_SAMPLES = 256  # in-distribution latents decoded to estimate a model's prong line
AXIS_SEED = 0


def start_quats(model: LatentModel, z: np.ndarray) -> np.ndarray:
    """Latents (K, L) -> (K, 4) fork orientations (w, x, y, z) at the first waypoint (t = 0)."""
    q = model.quat_slice
    if q is None:
        raise ValueError(f"model {model.family!r} has no quaternion dimensions, so no fork orientation "
                         f"(pose kinds {model.kinds})")
    return start_poses(model, z)[:, q]


def start_poses(model: LatentModel, z: np.ndarray) -> np.ndarray:
    """Latents (K, L) -> (K, D) metric poses at the first waypoint (trajectory models) or the poses themselves."""
    out = model.decode(z, 2)
    return out[:, 0] if model.is_trajectory_model else out


def prongs(quats: np.ndarray) -> np.ndarray:
    """(K, 4) -> (K, 3) unit prong directions in the world."""
    return quat_to_matrix(quats)[..., :, 2]


def tilt_deg(quats: np.ndarray) -> np.ndarray:
    """(K, 4) -> (K,) angle between the prongs and straight down."""
    return np.degrees(np.arccos(np.clip(-prongs(quats)[..., 2], -1.0, 1.0)))


def azimuth_deg(quats: np.ndarray) -> np.ndarray:
    """(K, 4) -> (K,) heading of the prongs' horizontal part in (-180, 180]; arbitrary when tilt is ~0."""
    p = prongs(quats)
    return np.degrees(np.arctan2(p[..., 1], p[..., 0]))


def prong_line_deg(quats: np.ndarray, axis_fork: np.ndarray) -> np.ndarray:
    """(K, 4) -> (K,) elevation of the prong line (fork-frame axis_fork) above horizontal, in [-90, 90]."""
    u = quat_to_matrix(quats) @ np.asarray(axis_fork, dtype=np.float64)
    return np.degrees(np.arcsin(np.clip(u[..., 2], -1.0, 1.0)))


def wrap_deg(a: np.ndarray) -> np.ndarray:
    """Angles into (-180, 180]."""
    return 180.0 - np.mod(180.0 - np.asarray(a, dtype=np.float64), 360.0)


def check_axis(axis_fork) -> np.ndarray:
    """A fork-frame prong-line axis: 3 finite numbers, normalised, perpendicular to the prongs (+z)."""
    a = np.asarray(axis_fork, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"prong axis: expected 3 finite numbers (a fork-frame direction), got {axis_fork!r}")
    n = float(np.linalg.norm(a))
    if n == 0.0 or abs(a[2]) > 1e-6 * n:
        raise ValueError(f"prong axis: expected a non-zero direction perpendicular to the prongs (+z of the "
                         f"fork frame, so its z component 0), got {axis_fork!r}")
    return a / n


def level_axis(quats: np.ndarray) -> np.ndarray:
    """The fork-frame axis perpendicular to the prongs that these orientations hold most level.

    Least squares: u = (cos a, sin a, 0) minimising sum_i (R_i u)_z^2, the smallest right
    singular vector of the (K, 2) matrix of R_i[2, 0:2]. Sign fixed so u_x >= 0 (a line has no direction).
    """
    r = quat_to_matrix(quats)
    if r.ndim != 3 or len(r) < 2:
        raise ValueError(f"need at least 2 orientations to find the level axis, got {len(r) if r.ndim == 3 else 1}")
    _, _, vt = np.linalg.svd(r[:, 2, :2], full_matrices=False)
    u = np.array([vt[-1, 0], vt[-1, 1], 0.0])
    if u[0] < 0 or (u[0] == 0 and u[1] < 0):
        u = -u
    return u


def latent_gaussian(model: LatentModel) -> tuple[np.ndarray, np.ndarray]:
    """Mean (L,) and covariance (L, L) of the training latents (latent_stats); N(0, I) where absent."""
    L = model.latent_dim
    stats = model.meta.get("latent_stats") or {}
    mean = np.asarray(stats.get("mean") or np.zeros(L), dtype=np.float64)
    cov = np.asarray(stats.get("cov") or np.eye(L), dtype=np.float64)
    if mean.shape != (L,) or cov.shape != (L, L) or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ValueError(f"model latent_stats: mean {mean.shape} / cov {cov.shape} do not fit latent_dim {L}")
    return mean, cov


def model_prong_axis(model: LatentModel) -> np.ndarray:
    """The prong line of a model: `level_axis` of the start poses it decodes from its training latents.

    Deterministic: AXIS_SAMPLES seeded draws from N(mean, cov) of the training latents.
    """
    mean, cov = latent_gaussian(model)
    # eigh, not Cholesky: a singular covariance (a latent the data never moved) still gives samples
    w, v = np.linalg.eigh(cov)
    draws = np.random.default_rng(AXIS_SEED).standard_normal((AXIS_SAMPLES, model.latent_dim))
    z = mean + (draws * np.sqrt(np.clip(w, 0.0, None))) @ v.T
    return level_axis(start_quats(model, z))


def fork_glyph(quat: np.ndarray, tip_m: np.ndarray, axis_fork: np.ndarray, *, prong_m: float = 0.03,
               handle_m: float = 0.12, width_m: float = 0.024, n_prongs: int = 4) -> list[np.ndarray]:
    """Line segments ((2, 3) arrays, metres, world frame) drawing a fork with its tip at tip_m.

    A handle along -z of the fork frame, a cross bar and n_prongs prongs spread along axis_fork.
    """
    r = quat_to_matrix(quat)
    z_w = r[:, 2]
    u_w = r @ check_axis(axis_fork)
    tip = np.asarray(tip_m, dtype=np.float64)
    base = tip - prong_m * z_w
    segments = [np.stack([base, base - handle_m * z_w])]
    half = 0.5 * width_m
    segments.append(np.stack([base - half * u_w, base + half * u_w]))
    for s in np.linspace(-half, half, n_prongs):
        segments.append(np.stack([base + s * u_w, tip + s * u_w]))
    return segments


def describe_axis(axis: np.ndarray) -> tuple[str, float]:
    """The world axis a rotation axis is closest to ("x forward", "y left", "z vertical") and the angle to it."""
    a = np.asarray(axis, dtype=np.float64)
    i = int(np.argmax(np.abs(a)))
    names = ("x (forward)", "y (left)", "z (vertical)")
    return names[i], math.degrees(math.acos(min(1.0, abs(float(a[i])) / max(float(np.linalg.norm(a)), 1e-300))))
