"""Fork geometry of decoded poses: the start pose, where the prongs point, and whether they are level.

Frames: the world is the demonstrations' robot-style frame (X forward, Y left,
Z up, table at Z = 0). The fork frame is the dataset's (`curvvae.data.raw`):
+z along the fork's centre line (marker at the handle's end -> tip), the tines
bent PRONG_BEND_RAD (0.4 rad, 22.9°) off it toward +y, spread along +x.
Quantities, all in degrees:

  tilt        angle between the tines (PRONGS_FORK) and straight down: the
              paper's "prongs 30° off vertical"
  azimuth     heading of the tines' horizontal part, atan2(p_y, p_x): the
              direction the fork leans toward, i.e. the side it approaches from
  prong line  elevation of the line the tines spread along (PRONG_LINE_FORK,
              the fork frame's x) above the horizontal; 0 means no prong is
              lower than the others

docs/reproduction.md gives the evidence for this reading of the fork frame
(the authors' notebooks, their start-angle measure, the paper's tilts).
Searches and plots can be given another prong-line axis.

Pure numpy on top of `LatentModel.decode`; never reads or writes files.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from curvvae.data.geometry import quat_to_matrix
from curvvae.data.raw import PRONG_BEND_RAD, PRONG_LINE_FORK, PRONGS_FORK, TIP_OFFSET_M

if TYPE_CHECKING:  # torch: the planner's processes judge tilts of decoded poses without importing it
    from curvvae.model import LatentModel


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
    """(K, 4) -> (K, 3) unit directions the tines point along, in the world."""
    return quat_to_matrix(quats) @ PRONGS_FORK


def centre_line(quats: np.ndarray) -> np.ndarray:
    """(K, 4) -> (K, 3) unit direction of the fork's centre line (handle end -> tip), the fork frame's +z."""
    return quat_to_matrix(quats)[..., :, 2]


def off_down_deg(v: np.ndarray) -> np.ndarray:
    """(..., 3) unit directions -> their angle from straight down, degrees."""
    return np.degrees(np.arccos(np.clip(-np.asarray(v)[..., 2], -1.0, 1.0)))


def tilt_deg(quats: np.ndarray) -> np.ndarray:
    """(K, 4) -> (K,) angle between the tines and straight down."""
    return off_down_deg(prongs(quats))


def start_tilt_deg(poses: np.ndarray, quat: slice = slice(3, 7)) -> float:
    """One trajectory's (n, D) metric poses -> the tilt at its first waypoint (quaternion at `quat`)."""
    return float(tilt_deg(poses[0, quat]))


def azimuth_deg(quats: np.ndarray) -> np.ndarray:
    """(K, 4) -> (K,) heading of the tines' horizontal part in (-180, 180]; arbitrary when tilt is ~0."""
    p = prongs(quats)
    return np.degrees(np.arctan2(p[..., 1], p[..., 0]))


def prong_line_deg(quats: np.ndarray, axis_fork: np.ndarray = PRONG_LINE_FORK) -> np.ndarray:
    """(K, 4) -> (K,) elevation of the prong line (fork-frame axis_fork) above horizontal, in [-90, 90]."""
    u = quat_to_matrix(quats) @ np.asarray(axis_fork, dtype=np.float64)
    return np.degrees(np.arcsin(np.clip(u[..., 2], -1.0, 1.0)))


def wrap_deg(a: np.ndarray) -> np.ndarray:
    """Angles into (-180, 180]."""
    return 180.0 - np.mod(180.0 - np.asarray(a, dtype=np.float64), 360.0)


def check_axis(axis_fork) -> np.ndarray:
    """A fork-frame prong-line axis: 3 finite numbers, normalised, perpendicular to the tines (PRONGS_FORK)."""
    a = np.asarray(axis_fork, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"prong axis: expected 3 finite numbers (a fork-frame direction), got {axis_fork!r}")
    n = float(np.linalg.norm(a))
    if n == 0.0 or abs(float(a @ PRONGS_FORK)) > 1e-6 * n:
        raise ValueError(f"prong axis: expected a non-zero direction perpendicular to the tines (fork-frame "
                         f"{np.round(PRONGS_FORK, 4).tolist()}), got {axis_fork!r}")
    return a / n


def level_axis(quats: np.ndarray) -> np.ndarray:
    """The fork-frame axis perpendicular to the tines that these orientations hold most level.

    Least squares: u = cos(a) e1 + sin(a) e2 (e1 = PRONG_LINE_FORK, e2 = PRONGS_FORK x e1, the plane
    perpendicular to the tines) minimising sum_i (R_i u)_z^2: the smallest right singular vector of the
    (K, 2) matrix of the two axes' heights. What the demonstrators keep level, for comparing with the
    fork's geometry (`curvvae analyse fork`). Sign fixed so u . e1 >= 0 (a line has no direction).
    """
    r = quat_to_matrix(quats)
    if r.ndim != 3 or len(r) < 2:
        raise ValueError(f"need at least 2 orientations to find the level axis, got {len(r) if r.ndim == 3 else 1}")
    e = np.stack([PRONG_LINE_FORK, np.cross(PRONGS_FORK, PRONG_LINE_FORK)], axis=1)  # (3, 2)
    _, _, vt = np.linalg.svd(r[:, 2, :] @ e, full_matrices=False)
    u = e @ vt[-1]
    return -u if u @ PRONG_LINE_FORK < 0 else u


def authors_start_angle_deg(quats: np.ndarray) -> np.ndarray:
    """(K, 4) -> (K,) the start angle as the paper's authors measured it (docs/reproduction.md, section 1).

    q' = (0, 0, 1, 0) q (a half turn about the world's Y), e_x its first static-xyz Euler angle, and
    angle = PRONG_BEND_RAD - e_x. It equals `tilt_deg` when the prong line is level (e_y = 0) and drifts
    from it as the fork rolls; kept as their definition, to compare with ours.
    """
    r = quat_to_matrix(quats)
    r = r * np.array([-1.0, 1.0, -1.0])[:, None]  # R' = R_y(pi) R: negate rows x and z
    e_x = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    return np.degrees(PRONG_BEND_RAD - e_x)


def latent_gaussian(model: LatentModel) -> tuple[np.ndarray, np.ndarray]:
    """Mean (L,) and covariance (L, L) of the model's latents (latent_stats); N(0, I) where absent."""
    L = model.latent_dim
    stats = model.meta.get("latent_stats") or {}
    mean = np.asarray(stats.get("mean") or np.zeros(L), dtype=np.float64)
    cov = np.asarray(stats.get("cov") or np.eye(L), dtype=np.float64)
    if mean.shape != (L,) or cov.shape != (L, L) or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ValueError(f"model latent_stats: mean {mean.shape} / cov {cov.shape} do not fit latent_dim {L}")
    return mean, cov


def latent_draws(model: LatentModel, n: int, seed: int = 0) -> np.ndarray:
    """(n, L) seeded draws from the Gaussian of the model's latents (`latent_gaussian`)."""
    mean, cov = latent_gaussian(model)
    # eigh, not Cholesky: a singular covariance (a latent the data never moved) still gives samples
    w, v = np.linalg.eigh(cov)
    draws = np.random.default_rng(seed).standard_normal((n, model.latent_dim))
    return mean + (draws * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def fork_glyph(quat: np.ndarray, tip_m: np.ndarray, axis_fork: np.ndarray = PRONG_LINE_FORK, *,
               prong_m: float = 0.03, handle_m: float = 0.12, width_m: float = 0.024,
               n_prongs: int = 4) -> list[np.ndarray]:
    """Line segments ((2, 3) arrays, metres, world frame) drawing a fork with its tip at tip_m.

    n_prongs tines along PRONGS_FORK, spread along axis_fork, a cross bar where they meet, and the
    handle from there toward the handle's end (TIP_OFFSET_M back along the centre line).
    """
    r = quat_to_matrix(quat)
    p_w = r @ PRONGS_FORK
    u_w = r @ check_axis(axis_fork)
    tip = np.asarray(tip_m, dtype=np.float64)
    base = tip - prong_m * p_w
    to_end = (tip - TIP_OFFSET_M * r[:, 2]) - base
    segments = [np.stack([base, base + handle_m * to_end / np.linalg.norm(to_end)])]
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
