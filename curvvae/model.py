"""One interface over every model family: latents in, metric trajectories out.

`LatentModel` is what an artifact loads into and what everything downstream
uses (evaluation, plots, the model server): encode demonstrations to latents,
decode a batch of latents to n waypoints in metric units with unit
quaternions, after inverting the normalisation. Families: "curvvae",
"betavae" (both `curvvae.models.vae.VAE`) and "pca".
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from curvvae.data.demos import Normaliser, quat_slice
from curvvae.models import fused
from curvvae.models.pca import PCA, PCAConfig
from curvvae.models.vae import VAE, VAEConfig

FAMILIES = ("curvvae", "betavae", "pca")
MAX_WAYPOINTS = 4096


@dataclass
class LatentModel:
    family: str
    net: VAE | PCA
    normaliser: Normaliser
    names: tuple[str, ...]
    kinds: tuple[str, ...]
    meta: dict = field(default_factory=dict)  # the artifact's JSON metadata (training, metrics, ...)
    # The trajectory decoder, made on first use from the weights as they are then: a LatentModel wraps a
    # trained network, whose weights never change afterwards.
    _grid: object = field(default=None, init=False, repr=False, compare=False)
    _metric: object = field(default=None, init=False, repr=False, compare=False)  # its de-normalisation parameters

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"unknown model family {self.family!r}; expected one of {FAMILIES}")

    # --- description ---------------------------------------------------------------------------
    @property
    def config(self) -> VAEConfig | PCAConfig:
        return self.net.config

    @property
    def latent_dim(self) -> int:
        return self.config.latent_dim

    @property
    def data_dim(self) -> int:
        return self.config.data_dim

    @property
    def is_trajectory_model(self) -> bool:
        return self.config.time_input

    @property
    def quat_slice(self) -> slice | None:
        return quat_slice(self.kinds)

    # --- normalised space ----------------------------------------------------------------------
    def encode_normalised(self, data: np.ndarray, times: np.ndarray | None = None) -> np.ndarray:
        """Noiseless embedding f(x) (the mean) of normalised data.

        Trajectory models: data (N, T, D) with times (T,) -> (N, T, L), one latent per sample
        (PCA gives one per trajectory, repeated over T). Pose models: (P, D) -> (P, L).
        """
        data = np.asarray(data, dtype=np.float64)
        if self.family == "pca":
            z = self.net.encode(data)
            return np.repeat(z[:, None, :], data.shape[1], axis=1) if self.is_trajectory_model else z
        with torch.no_grad():
            if self.is_trajectory_model:
                if times is None:
                    raise ValueError("a trajectory model needs the sample times to encode")
                N, T, D = data.shape
                x = torch.as_tensor(data.reshape(-1, D), dtype=torch.float32)
                t = torch.as_tensor(np.tile(np.asarray(times, dtype=np.float64), N), dtype=torch.float32)
                mu, _ = self.net.encode(x, t)
                return mu.numpy().astype(np.float64).reshape(N, T, -1)
            mu, _ = self.net.encode(torch.as_tensor(data, dtype=torch.float32))
            return mu.numpy().astype(np.float64)

    def trajectory_latents(self, data: np.ndarray, times: np.ndarray) -> np.ndarray:
        """One latent per demonstration (N, L): the mean embedding over its samples."""
        return self.encode_normalised(data, times).mean(axis=1)

    def decode_normalised(self, z: np.ndarray, n: int = 64, times: np.ndarray | None = None) -> np.ndarray:
        """Latents (K, L) -> (K, n, D) trajectories (trajectory models) or (K, D) poses, normalised."""
        z = self._check_latents(z)
        if not self.is_trajectory_model:
            if self.family == "pca":
                return self.net.decode(z)
            with torch.no_grad():
                return self.net.decode(torch.as_tensor(z, dtype=torch.float32)).numpy().astype(np.float64)
        t = self._waypoint_times(n) if times is None else np.asarray(times, dtype=np.float64)
        if self.family == "pca":
            traj = self.net.decode(z)  # (K, T, D) on the training time grid
            # linear in time between the grid samples (uniform grid on [0, 1], clamped at the ends)
            pos = np.clip(t, 0.0, 1.0) * (self.config.n_times - 1)
            i0 = np.minimum(np.floor(pos).astype(int), self.config.n_times - 2)
            w = (pos - i0)[None, :, None]
            return traj[:, i0] * (1.0 - w) + traj[:, i0 + 1] * w
        return np.asarray(self._trajectory_decoder()(z, t), dtype=np.float64)

    def _torch_grid(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        return self.net.decode_grid(torch.as_tensor(z, dtype=torch.float32),
                                    torch.as_tensor(t, dtype=torch.float32)).numpy()

    # --- metric space --------------------------------------------------------------------------
    def to_metric(self, x_norm: np.ndarray) -> np.ndarray:
        """Invert the normalisation; quaternions renormalised to unit length, in the hemisphere of the
        training data's mean quaternion (fused.to_metric, the decoder's own pass)."""
        return fused.to_metric(x_norm, self._metric_params())

    def _metric_params(self) -> np.ndarray:
        if self._metric is None:
            q = self.quat_slice
            self._metric = fused.GridDecoder.metric_params(
                self.normaliser.scale, self.normaliser.mean, q, None if q is None else self.normaliser.mean[q])
        return self._metric

    def decode(self, z: np.ndarray, n: int = 64) -> np.ndarray:
        """Latents (K, L) -> (K, n, D) metric trajectories (or (K, D) poses for pose models)."""
        if self.is_trajectory_model and self.family != "pca":
            self._trajectory_decoder()
            if isinstance(self._grid, fused.GridDecoder):  # de-normalised in the same C pass
                return self._grid(self._check_latents(z), self._waypoint_times(n), self._metric_params())
        return self.to_metric(self.decode_normalised(z, n))

    def trusted_decoder(self):
        """`decode` for a caller whose latents are checked already (the model server's codec checked them):
        `(z, n) -> (poses, finite)`, z C-contiguous float64 (K, latent_dim) and finite, 2 <= n <= MAX_WAYPOINTS;
        poses as `decode` gives them and whether every number in them is finite. A trajectory model's only.

        The fused decoder's check of its inputs and outputs is then one C call with the decoding (the
        model server's hot path); other families decode through `decode` and check with numpy."""
        if not self.is_trajectory_model:
            raise ValueError(f"a {self.family} pose model has no trajectories")
        if self.family != "pca" and isinstance(self._trajectory_decoder(), fused.GridDecoder):
            grid, metric = self._grid, self._metric_params()
            return lambda z, n: grid.decode(z, _unit_times32(n), metric)

        def decode(z: np.ndarray, n: int) -> tuple[np.ndarray, bool]:
            poses = self.decode(z, n)
            return poses, bool(np.isfinite(poses).all())
        return decode

    def _trajectory_decoder(self):
        # The fused C decoder for the architecture it supports (NativeUnavailable where it is not built);
        # torch for any other.
        if self._grid is None:
            if fused.supports(self.net):
                self._grid = fused.GridDecoder(self.net)
            else:
                self._grid = self._torch_grid
        return self._grid

    # --- checks --------------------------------------------------------------------------------
    def _check_latents(self, z) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        if z.ndim == 1:
            z = z[None, :]
        if z.ndim != 2 or z.shape[1] != self.latent_dim:
            raise ValueError(f"latents must have shape (K, {self.latent_dim}), got {z.shape}")
        if not math.isfinite(float(z.sum())):  # one reduction; a finite sum means finite entries
            if not np.all(np.isfinite(z)):
                raise ValueError("latents must be finite (got NaN or inf)")
        return z

    @staticmethod
    def _waypoint_times(n: int) -> np.ndarray:
        if not isinstance(n, (int, np.integer)) or not (2 <= n <= MAX_WAYPOINTS):
            raise ValueError(f"number of waypoints must be an integer in [2, {MAX_WAYPOINTS}], got {n!r}")
        return _unit_times(int(n))


@functools.lru_cache(maxsize=64)
def _unit_times(n: int) -> np.ndarray:
    """n times evenly spaced on [0, 1] (read-only: shared between calls, so a decode does not pay for linspace)."""
    t = np.linspace(0.0, 1.0, n)
    t.flags.writeable = False
    return t


@functools.lru_cache(maxsize=64)
def _unit_times32(n: int) -> np.ndarray:
    """`_unit_times(n)` in the fused decoder's float32."""
    t = _unit_times(n).astype(np.float32)
    t.flags.writeable = False
    return t
