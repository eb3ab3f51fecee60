"""Settings of the model server (layered: defaults -> TOML [model_server] -> CURVVAE_* env -> flags)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import curvvae
from services.runtime.config import ServiceSettings, setting

DEFAULT_MODELS_DIR = Path(curvvae.__file__).parent / "default_models"


@dataclasses.dataclass(frozen=True)
class ModelServerSettings(ServiceSettings):
    """curvvae-model-server: serves latent -> trajectory queries for every artifact in a folder."""

    name: str = setting("model_server", help="service name: liveliness key, event key and metric prefix")
    models_dir: Path = setting(DEFAULT_MODELS_DIR, help="folder of artifact folders; each is served under its name")
    default_model: str = setting("curvvae", help="model used when a request names none")
    reload_interval_s: float = setting(1.0, help="how often to look for changed artifacts (0 = never)",
                                       min=0.0, max=3600.0)
    torch_threads: int = setting(1, help="torch intra-op threads (1: never starve the controller)", min=1, max=256)
    ood_mahalanobis: float = setting(5.0, help="flag latents farther than this (Mahalanobis) from the model's "
                                     "training latents", min=0.0, max=1e6)
    ood_prior_mahalanobis: float = setting(5.0, help="the same limit for models whose training latents are not "
                                           "published (latent_stats source 'prior'): distance to N(0, I)",
                                           min=0.0, max=1e6)
    max_latents: int = setting(10000, help="most latents in one trajectory request", min=1, max=10000)
