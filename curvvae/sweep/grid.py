"""What the sweep trains: the paper's Fig. 4 grids and budget, `SweepConfig`, and its plan of rows.

`SweepConfig()` is the default budget, `SweepConfig.paper()` the authors' full one; `plan` lists
one row (a dict of the CSV's key fields) per model the config asks for.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from curvvae.evaluate import POSE_TRAIN_POINTS
from curvvae.models.vae import VAEConfig
from curvvae.train import TrainConfig

# The authors' Fig. 4 grids (notebook "Pre-calculations Required for Figure 4"). Their beta list has
# 13 entries, 1e-5 twice; the sweep keeps the 12 distinct values (the repeat only added seeds).
PAPER_BETAS = (1e-5, 1e-4, 1e-3, 2e-3, 3e-3, 5e-3, 7e-3, 1e-2, 2e-2, 4e-2, 0.1, 1.0)
PAPER_GAMMAS = (1e-5, 5e-5, 1e-4, 2e-4, 3e-4, 5e-4, 7e-4, 8e-4, 9e-4, 1e-3, 2e-3, 4e-3, 1e-2, 0.1, 1.0, 10.0)
PAPER_LRS = (1e-5, 5e-5, 1e-4)
PAPER_BATCHES = 24_000  # 2,400 calls x 10 batches of 256 in the notebook
PAPER_SEEDS = 10
FAMILIES = ("betavae", "curvvae", "pca")


@dataclass
class SweepConfig:
    """What to train. The defaults are the default budget: both of the paper's grids, one of its
    learning rates, 3 seeds, a quarter of its batches."""

    batches: int = 6000  # per model; paper 24,000 (CurvVAE's test RMSE has levelled off by 6,000 at lr 1e-4)
    seeds: int = 3  # seeds 0 .. seeds-1 per grid point; paper 10
    betas: tuple[float, ...] = PAPER_BETAS  # beta-VAE grid (gamma = 0)
    gammas: tuple[float, ...] = PAPER_GAMMAS  # CurvVAE grid, at beta = curvvae_beta
    lrs: tuple[float, ...] = (1e-4,)  # subset of PAPER_LRS; paper: all three
    curvvae_beta: float = 1e-5
    pca_dims: tuple[int, ...] = (0, 1, 2, 3)
    latent_dim: int = VAEConfig.latent_dim
    hidden: int = 1000
    batch_size: int = TrainConfig.batch_size
    curv_samples: int = VAEConfig.curv_samples
    curv_step: float = 0.5  # the Fig. 4 notebook's epsilon_scale, fixed
    curv_step_jitter: tuple[float, float] = (1.0, 1.0)
    train_points: int = POSE_TRAIN_POINTS
    split_seed: int = 1  # the notebook's np.random.seed(1) (its generator differs: another 200 points)
    units: str = "paper"  # "paper" | "project" (see curvvae.sweep.training)
    trainer: str = "auto"  # "auto" | "ensemble" | "sequential"
    device: str = "auto"  # "auto" (cuda when torch sees one) | "cpu" | "cuda"
    group_size: int = 0  # ensemble members per group; 0: 512 on a GPU, 16 on a CPU
    workers: int = 0  # single-model trainer processes on a CPU, one core each; 0: one per core
    log_every: int = 100

    def __post_init__(self) -> None:
        for name in ("betas", "gammas", "lrs", "pca_dims", "curv_step_jitter"):
            setattr(self, name, tuple(getattr(self, name)))
        self.pca_dims = tuple(int(d) for d in self.pca_dims)
        checks = [
            (self.batches >= 1, f"batches must be >= 1, got {self.batches}"),
            (self.seeds >= 1, f"seeds must be >= 1, got {self.seeds}"),
            (all(math.isfinite(b) and b >= 0 for b in self.betas), f"betas must be finite and >= 0, got {self.betas}"),
            (all(math.isfinite(g) and g > 0 for g in self.gammas),
             f"gammas must be finite and > 0 (gamma = 0 is the beta-VAE grid), got {self.gammas}"),
            (all(math.isfinite(lr) and lr > 0 for lr in self.lrs), f"learning rates must be > 0, got {self.lrs}"),
            (bool(self.betas or self.gammas or self.pca_dims), "nothing to sweep: no betas, gammas or PCA dims"),
            (not (self.betas or self.gammas) or bool(self.lrs), "VAE rows need at least one learning rate"),
            (math.isfinite(self.curvvae_beta) and self.curvvae_beta >= 0,
             f"curvvae_beta must be >= 0, got {self.curvvae_beta}"),
            (all(0 <= d <= 7 for d in self.pca_dims), f"PCA dims must be in 0..7, got {self.pca_dims}"),
            (self.latent_dim >= 1 and self.hidden >= 1, "latent_dim and hidden must be >= 1"),
            (self.train_points >= 2, f"train_points must be >= 2, got {self.train_points}"),
            (self.units in ("paper", "project"), f"units must be 'paper' or 'project', got {self.units!r}"),
            (self.trainer in ("auto", "ensemble", "sequential"),
             f"trainer must be auto, ensemble or sequential, got {self.trainer!r}"),
            (self.device in ("auto", "cpu", "cuda"), f"device must be auto, cpu or cuda, got {self.device!r}"),
            (self.group_size >= 0, f"group_size must be >= 0, got {self.group_size}"),
            (self.workers >= 0, f"workers must be >= 0, got {self.workers}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        VAEConfig(**self._vae_kwargs(self.curvvae_beta, 1e-3))  # validates the VAE settings once

    @classmethod
    def paper(cls, **overrides) -> SweepConfig:
        """The authors' full budget: 24,000 batches, 10 seeds, both grids, three learning rates."""
        return cls(**{"batches": PAPER_BATCHES, "seeds": PAPER_SEEDS, "lrs": PAPER_LRS, **overrides})

    def _vae_kwargs(self, beta: float, gamma: float) -> dict:
        return dict(data_dim=7, latent_dim=self.latent_dim, hidden=(self.hidden,), time_input=False, beta=beta,
                    gamma=gamma, curv_samples=self.curv_samples, curv_step=self.curv_step,
                    curv_step_jitter=self.curv_step_jitter)

    def vae_config(self, row: dict) -> VAEConfig:
        return VAEConfig(**self._vae_kwargs(row["beta"], row["gamma"]))

    def train_config(self, row: dict) -> TrainConfig:
        return TrainConfig(batches=self.batches, batch_size=self.batch_size, lr=row["lr"], seed=row["seed"],
                           log_every=min(self.log_every, self.batches))

    def settings(self) -> dict:
        """What a row's numbers depend on besides its key; a folder's rows must all share these."""
        return {k: v for k, v in self.to_dict().items() if k in (
            "latent_dim", "hidden", "batch_size", "curv_samples", "curv_step", "curv_step_jitter", "train_points",
            "split_seed", "units")}

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d


def plan(cfg: SweepConfig) -> list[dict]:
    """Every model the config asks for, as CSV-key dicts: beta-VAE, then CurvVAE, then PCA."""
    rows = []
    for lr in cfg.lrs:
        for seed in range(cfg.seeds):
            rows += [dict(family="betavae", latent_dim=cfg.latent_dim, beta=b, gamma=0.0, lr=lr, seed=seed,
                          batches=cfg.batches) for b in cfg.betas]
            rows += [dict(family="curvvae", latent_dim=cfg.latent_dim, beta=cfg.curvvae_beta, gamma=g, lr=lr,
                          seed=seed, batches=cfg.batches) for g in cfg.gammas]
    rows += [dict(family="pca", latent_dim=d, beta=None, gamma=None, lr=None, seed=None, batches=None)
             for d in cfg.pca_dims]
    return rows
