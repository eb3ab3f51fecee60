"""Settings of the model server (layered: defaults -> TOML [model_server] -> CURVVAE_* env -> flags)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import curvvae
from curvvae_proto.messages import MAX_LATENTS
from services.runtime.config import ServiceSettings, setting

from .core import ServiceConfig

DEFAULT_MODELS_DIR = Path(curvvae.__file__).parent / "default_models"
# The model service's configuration is the one source of every default below that it reads: each such
# setting takes its default from it, and `service_config` gives back exactly `ServiceConfig()` when
# nothing is set (tests/services/model_server/test_config.py).
CORE = ServiceConfig()


@dataclasses.dataclass(frozen=True)
class ModelServerSettings(ServiceSettings):
    """curvvae-model-server: serves latent -> trajectory queries for every artifact in a folder."""

    name: str = setting("model_server", help="service name: liveliness key, event key and metric prefix")
    models_dir: Path = setting(DEFAULT_MODELS_DIR, help="folder of artifact folders; each is served under its name")
    default_model: str = setting(CORE.default_model, help="model used when a request names none")
    reload_interval_s: float = setting(1.0, help="how often to look for changed artifacts (0 = never)",
                                       min=0.0, max=3600.0)
    torch_threads: int = setting(1, help="torch intra-op threads (1: never starve the controller)", min=1, max=256)
    ood_mahalanobis: float = setting(CORE.ood_mahalanobis, help="flag latents farther than this (Mahalanobis) from "
                                     "the model's training latents", min=0.0, max=1e6)
    ood_prior_mahalanobis: float = setting(CORE.ood_prior_mahalanobis, help="the same limit for models whose training "
                                           "latents are not published (latent_stats source 'prior'): distance to "
                                           "N(0, I)", min=0.0, max=1e6)
    max_latents: int = setting(CORE.max_latents, help="most latents in one trajectory request", min=1,
                              max=MAX_LATENTS)

    def service_config(self) -> ServiceConfig:
        """The model service's configuration with these settings applied; the rest of it is the core's own."""
        return dataclasses.replace(CORE, default_model=self.default_model, ood_mahalanobis=self.ood_mahalanobis,
                                   ood_prior_mahalanobis=self.ood_prior_mahalanobis, max_latents=self.max_latents)
