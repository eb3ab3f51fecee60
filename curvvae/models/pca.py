"""PCA baseline with the same encode/decode interface as the VAEs.

Trajectory setting: each demonstration (T samples x D) is one vector of T*D
numbers; pose setting: each pose is one D-vector. Latents are whitened (unit
variance over the training set) so they live on the same scale as a VAE's
N(0, I) latents; latent_dim may be 0 (the mean alone, the Fig. 4 "PCA 0-D").
Works in normalised units; numpy only (no torch needed to fit or decode).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from curvvae.data.demos import FORK_POSE_NAMES
from curvvae.models import LATENT_DIM


@dataclass
class PCAConfig:
    data_dim: int = len(FORK_POSE_NAMES)  # D
    latent_dim: int = LATENT_DIM
    time_input: bool = True  # True: whole trajectories; False: single poses
    n_times: int = 64  # T, trajectory setting only

    def __post_init__(self) -> None:
        if self.data_dim < 1:
            raise ValueError(f"data_dim must be >= 1, got {self.data_dim}")
        if self.latent_dim < 0:
            raise ValueError(f"latent_dim must be >= 0, got {self.latent_dim}")
        if self.time_input and self.n_times < 2:
            raise ValueError(f"n_times must be >= 2, got {self.n_times}")

    @property
    def family(self) -> str:
        return "pca"

    @property
    def vector_dim(self) -> int:
        return self.data_dim * self.n_times if self.time_input else self.data_dim

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PCAConfig":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown PCA config field(s): {sorted(unknown)}")
        return cls(**d)


class PCA:
    def __init__(self, config: PCAConfig, mean: np.ndarray, components: np.ndarray, scales: np.ndarray):
        self.config = config
        self.mean = np.asarray(mean, dtype=np.float64)  # (V,)
        self.components = np.asarray(components, dtype=np.float64)  # (L, V), orthonormal rows
        self.scales = np.asarray(scales, dtype=np.float64)  # (L,) std of each latent on the training set
        V, L = config.vector_dim, config.latent_dim
        if self.mean.shape != (V,) or self.components.shape != (L, V) or self.scales.shape != (L,):
            raise ValueError(f"PCA arrays have shapes {self.mean.shape}, {self.components.shape}, "
                             f"{self.scales.shape}; expected ({V},), ({L}, {V}), ({L},)")

    @classmethod
    def fit(cls, config: PCAConfig, data: np.ndarray) -> "PCA":
        """data: (N, T, D) trajectories or (P, D) poses, normalised."""
        X = cls._flatten(config, data)
        if X.shape[0] < max(config.latent_dim, 1) + 1:
            raise ValueError(f"PCA with {config.latent_dim} dims needs more than {X.shape[0]} samples")
        mean = X.mean(axis=0)
        _, sing, vt = np.linalg.svd(X - mean, full_matrices=False)
        L = config.latent_dim
        if L > len(sing):
            raise ValueError(f"latent_dim {L} exceeds the data's rank bound {len(sing)}")
        scales = sing[:L] / np.sqrt(max(X.shape[0] - 1, 1))
        scales = np.where(scales > 0, scales, 1.0)
        return cls(config, mean, vt[:L], scales)

    @staticmethod
    def _flatten(config: PCAConfig, data: np.ndarray) -> np.ndarray:
        data = np.asarray(data, dtype=np.float64)
        if config.time_input:
            if data.ndim != 3 or data.shape[1:] != (config.n_times, config.data_dim):
                raise ValueError(f"expected trajectories (N, {config.n_times}, {config.data_dim}), got {data.shape}")
            return data.reshape(data.shape[0], -1)
        if data.ndim != 2 or data.shape[1] != config.data_dim:
            raise ValueError(f"expected poses (P, {config.data_dim}), got {data.shape}")
        return data

    def encode(self, data: np.ndarray) -> np.ndarray:
        """(N, T, D) or (P, D) -> (N, L) whitened latents."""
        return (self._flatten(self.config, data) - self.mean) @ self.components.T / self.scales

    def decode(self, z: np.ndarray) -> np.ndarray:
        """(K, L) -> (K, T, D) trajectories or (K, D) poses, normalised units."""
        L = self.config.latent_dim
        z = np.asarray(z, dtype=np.float64)
        # (K, L), or flat; reshape(-1, 0) is undefined, so the 0-D model counts rows itself
        K = z.shape[0] if z.ndim == 2 else (z.size // L if L else 1)
        z = z.reshape(K, L)
        X = self.mean + (z * self.scales) @ self.components
        if self.config.time_input:
            return X.reshape(-1, self.config.n_times, self.config.data_dim)
        return X

    def state(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean, "components": self.components, "scales": self.scales}
