"""Reconstruction error exactly as the paper defines it, and the data splits it is measured on.

RMSE = sqrt(mean over points of |x - g(f(x))|^2), in normalised units, with
the noiseless embedding f(x) (the encoder's mean, no sampling).

  * pose setting (Fig. 4): every pose is a point; 200 poses drawn for
    training, all the others are the test set.
  * trajectory setting: every sample (x_a, t_a) of a demonstration is
    embedded and decoded at every time t_b of the same demonstration; the
    mean runs over all (a, b) pairs, as in training. PCA embeds whole
    trajectories. Demonstrations are split into train/test sets.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from curvvae.data.demos import DataError, DemoSet
from curvvae.model import LatentModel

TEST_FRACTION = 0.2  # trajectory setting: share of demonstrations held out for testing
POSE_TRAIN_POINTS = 200  # pose setting (Fig. 4): poses drawn for training, the others are the test set


@dataclass
class Split:
    """Which demonstrations (trajectory setting) or flat pose indices (pose setting) train; the rest test."""

    setting: str  # "trajectory" | "pose"
    train: list[int]
    test: list[int]
    seed: int

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Split":
        return cls(setting=d["setting"], train=[int(i) for i in d["train"]], test=[int(i) for i in d["test"]],
                   seed=int(d["seed"]))


def make_split(demos: DemoSet, setting: str, seed: int = 0, test_fraction: float = TEST_FRACTION,
               train_points: int = POSE_TRAIN_POINTS) -> Split:
    rng = np.random.default_rng(seed)
    if setting == "pose":
        total = demos.poses.shape[0] * demos.poses.shape[1]
        if not 1 <= train_points < total:
            raise DataError(f"train_points must be in [1, {total - 1}] for {total} poses, got {train_points}")
        perm = rng.permutation(total)
        return Split("pose", sorted(perm[:train_points].tolist()), sorted(perm[train_points:].tolist()), seed)
    if setting != "trajectory":
        raise ValueError(f"setting must be 'trajectory' or 'pose', got {setting!r}")
    n = demos.poses.shape[0]
    if not 0.0 <= test_fraction < 1.0:
        raise DataError(f"test_fraction must be in [0, 1), got {test_fraction}")
    n_test = int(round(test_fraction * n))
    if n - n_test < 2:
        raise DataError(f"{n} demonstrations leave {n - n_test} for training; need at least 2")
    perm = rng.permutation(n)
    return Split("trajectory", sorted(perm[n_test:].tolist()), sorted(perm[:n_test].tolist()), seed)


def split_data(x_norm: np.ndarray, split: Split, which: str) -> np.ndarray:
    """Training or test part of normalised (N, T, D) data: (n, T, D) trajectories or (p, D) poses."""
    idx = np.asarray(split.train if which == "train" else split.test, dtype=int)
    if split.setting == "pose":
        return x_norm.reshape(-1, x_norm.shape[-1])[idx]
    return x_norm[idx]


def rmse(model: LatentModel, data: np.ndarray, times: np.ndarray | None = None, chunk: int = 16) -> float:
    """The paper's RMSE of normalised data under the model's noiseless embedding."""
    if len(data) == 0:
        return float("nan")
    if not model.is_trajectory_model:
        z = model.encode_normalised(data)
        err = model.decode_normalised(z) - data
        return float(np.sqrt(np.mean(np.sum(err ** 2, axis=-1))))
    if model.family == "pca":
        z = model.trajectory_latents(data, times)
        err = model.decode_normalised(z, times=times) - data
        return float(np.sqrt(np.mean(np.sum(err ** 2, axis=-1))))
    # VAE: embed every (x_a, t_a), decode at every t_b of the same demonstration.
    total, count = 0.0, 0
    for lo in range(0, len(data), chunk):
        block = data[lo:lo + chunk]  # (n, T, D)
        n, T, D = block.shape
        z = model.encode_normalised(block, times).reshape(n * T, -1)  # one latent per (demo, a)
        recon = model.decode_normalised(z, times=times).reshape(n, T, T, D)  # (demo, a, b, D)
        err = recon - block[:, None, :, :]
        total += float(np.sum(err ** 2))
        count += n * T * T
    return float(np.sqrt(total / count))


def evaluate(model: LatentModel, demos: DemoSet, split: Split | None = None) -> dict:
    """Train/test RMSE; with no split (or data the model was not trained on) everything is test."""
    if demos.dim != model.data_dim or (model.is_trajectory_model and model.family == "pca"
                                       and demos.poses.shape[1] != model.config.n_times):
        raise DataError(f"data has poses of shape {demos.poses.shape[1:]}, the model was trained on "
                        f"D={model.data_dim}" + (f", T={model.config.n_times}" if model.family == "pca" else ""))
    times = demos.t if model.is_trajectory_model else None
    x_norm = model.normaliser.forward(demos.poses)  # the model's own normalisation
    if split is None:
        x = x_norm if model.is_trajectory_model else x_norm.reshape(-1, demos.dim)
        return {"train_rmse": None, "test_rmse": rmse(model, x, times), "n_train": 0, "n_test": len(x)}
    train, test = split_data(x_norm, split, "train"), split_data(x_norm, split, "test")
    return {"train_rmse": rmse(model, train, times), "test_rmse": rmse(model, test, times) if len(test) else None,
            "n_train": len(train), "n_test": len(test)}


def decoder_range(model: LatentModel, radii, directions: int = 256, seed: int = 0, n: int = 64) -> list[dict]:
    """How the decoder behaves as |z - center| grows along random directions: evidence of its useful range.

    center: the mean of the model's latent statistics (0 for the prior). Per radius, over `directions`
    seeded random unit directions and every waypoint: the raw (de-normalised, before renormalisation)
    quaternion's distance from unit length |‖q‖ - 1| (median and 95th percentile; 0 for a decoder that
    stays on the data it learned from), and the median distance of the decoded start position from
    the center's (mm).
    """
    q = model.quat_slice
    if q is None or not model.is_trajectory_model:
        raise ValueError("decoder_range needs a trajectory model with quaternion outputs")
    stats = model.meta.get("latent_stats") or {}
    center = np.asarray(stats.get("mean", [0.0] * model.latent_dim), dtype=np.float64)
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(directions, model.latent_dim))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    start0 = model.normaliser.inverse(model.decode_normalised(center[None], n))[0, 0, :3]
    rows = []
    for r in radii:
        raw = model.normaliser.inverse(model.decode_normalised(center + float(r) * u, n))  # (K, n, D)
        off = np.abs(np.linalg.norm(raw[..., q], axis=-1) - 1.0)
        start_mm = 1e3 * np.linalg.norm(raw[:, 0, :3] - start0, axis=-1)
        rows.append({"radius": float(r), "quat_norm_error_median": float(np.median(off)),
                     "quat_norm_error_p95": float(np.percentile(off, 95)),
                     "start_offset_mm_median": float(np.median(start_mm))})
    return rows
