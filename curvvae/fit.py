"""Demonstrations in, artifact out: split, train any model family, measure, save.

This is what `curvvae train` and the pipeline run; kept apart from the CLI so
that sweeps and tests call it directly.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from curvvae import artifact
from curvvae.data.demos import DemoSet
from curvvae.evaluate import POSE_TRAIN_POINTS, TEST_FRACTION, Split, evaluate, make_split, split_data
from curvvae.model import LatentModel
from curvvae.models.pca import PCA, PCAConfig
from curvvae.models.vae import VAEConfig
from curvvae.train import TrainConfig, train_vae


@dataclass
class FitResult:
    model: LatentModel
    split: Split
    metrics: dict
    curve: dict
    seconds: float
    fused: bool
    kernel_variant: str | None = None  # a VAE's: the fused kernels' build it was trained with (train.TrainResult)
    threads: int | None = None  # and the threads its training step ran on


def latent_stats(model: LatentModel, demos: DemoSet, split: Split) -> dict:
    """Where the training data sits in latent space (for out-of-distribution flags and searches).

    "source": "training" says these are the model's own training latents (an imported model whose
    training latents are unknown has "prior" instead; curvvae.importers).
    """
    x_train = split_data(model.normaliser.forward(demos.poses), split, "train")
    if model.latent_dim == 0:
        return {"source": "training", "mean": [], "std": [], "min": [], "max": [], "cov": []}
    if model.is_trajectory_model:
        z = model.trajectory_latents(x_train, demos.t)  # one per demonstration
    else:
        z = model.encode_normalised(x_train)
    cov = np.atleast_2d(np.cov(z, rowvar=False)) if len(z) > 1 else np.zeros((model.latent_dim,) * 2)
    return {"source": "training", "mean": z.mean(0).tolist(), "std": z.std(0).tolist(), "min": z.min(0).tolist(),
            "max": z.max(0).tolist(), "cov": cov.tolist(), "count": int(len(z)),
            "per": "demonstration" if model.is_trajectory_model else "pose"}


def fit(demos: DemoSet, family: str, setting: str = "trajectory", *, latent_dim: int = VAEConfig.latent_dim,
        beta: float | None = None, gamma: float | None = None, hidden: tuple[int, ...] = VAEConfig.hidden,
        train: TrainConfig | None = None, split: Split | None = None, test_fraction: float = TEST_FRACTION,
        train_points: int = POSE_TRAIN_POINTS, progress: bool = True) -> FitResult:
    """Train one model. family: curvvae | betavae | pca; setting: trajectory | pose."""
    train = train or TrainConfig()
    split = split or make_split(demos, setting, seed=train.seed, test_fraction=test_fraction,
                                train_points=train_points)
    time_input = setting == "trajectory"
    x_train = split_data(demos.normalised(), split, "train")
    t0 = time.perf_counter()
    fused = False
    ran_on: tuple = (None, None)
    curve: dict = {}
    if family == "pca":
        cfg = PCAConfig(data_dim=demos.dim, latent_dim=latent_dim, time_input=time_input,
                        n_times=demos.poses.shape[1])
        net = PCA.fit(cfg, x_train)
    elif family in ("curvvae", "betavae"):
        if family == "betavae":
            if gamma not in (None, 0, 0.0):
                raise ValueError(f"a beta-VAE has no curvature term: gamma must be 0, got {gamma}")
            gamma = 0.0
        else:
            gamma = VAEConfig.gamma if gamma is None else gamma
            if not gamma > 0:
                raise ValueError(f"a CurvVAE needs gamma > 0 (gamma = 0 is the beta-VAE), got {gamma}")
        cfg = VAEConfig(data_dim=demos.dim, latent_dim=latent_dim, hidden=tuple(hidden), time_input=time_input,
                        beta=VAEConfig.beta if beta is None else beta, gamma=gamma)
        result = train_vae(cfg, train, x_train, demos.t if time_input else None, progress=progress)
        net, curve, fused = result.model, result.curve, result.fused
        ran_on = (result.kernel_variant, result.threads)
    else:
        raise ValueError(f"unknown model family {family!r}; expected curvvae, betavae or pca")
    seconds = time.perf_counter() - t0
    model = LatentModel(family=family, net=net, normaliser=demos.normaliser, names=demos.names, kinds=demos.kinds)
    metrics = evaluate(model, demos, split)
    metrics["train_seconds"] = seconds
    if curve:
        metrics["final_loss"] = {k: curve[k][-1] for k in ("total", "recon", "kl", "curvature")}
    return FitResult(model=model, split=split, metrics=metrics, curve=curve, seconds=seconds, fused=fused,
                     kernel_variant=ran_on[0], threads=ran_on[1])


def save_fit(result: FitResult, demos: DemoSet, out_dir: str | Path, train: TrainConfig | None,
             data_path: str | None = None) -> Path:
    """The fit as an artifact. Its training metadata holds the TrainConfig (deterministic included) and, for a
    VAE, the kernels' build and the thread count it was trained with (`artifact.trained_with` reads them)."""
    ran_on = {} if result.kernel_variant is None else {"kernel_variant": result.kernel_variant,
                                                       "threads": result.threads}
    meta = {
        "training": {**(train.to_dict() if train and result.model.family != "pca" else {}),
                     "fused_kernels": result.fused, **ran_on, "seconds": result.seconds},
        "data": {"fingerprint": demos.fingerprint(), "path": data_path, "n_demonstrations": int(demos.poses.shape[0]),
                 "n_times": int(demos.poses.shape[1]), "times": demos.t.tolist(),
                 "source": demos.meta.get("source")},
        "split": result.split.to_dict(),
        "metrics": result.metrics,
        "latent_stats": latent_stats(result.model, demos, result.split),
    }
    path = artifact.save(result.model, out_dir, meta, result.curve)
    result.model.meta = json.loads((path / artifact.META).read_text())  # what was written, checksum included
    return path
