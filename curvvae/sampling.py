"""Where a training step's random draws come from: batches of pairs and curvature points.

Trajectory setting: pick a demonstration and two of its time indices a, b
(encode (x_a, t_a), decode at t_b); pose setting: one pose (x_a = x_b, no
time). Then the reparameterisation noise, and, for the curvature term, points
from a Gaussian fitted to the batch's noisy embeddings and steps on a sphere.

`BatchSampler` does it in numpy; `curvvae.models.fused.CSampler` does the same
in C and is used whenever that library loads. Both fill `SampleBuffers`.
"""

from __future__ import annotations

import numpy as np


def sample_table(data: np.ndarray, times: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, int]:
    """Every sample as one float32 row, its time appended in the trajectory setting.

    A batch's encoder input is then one gather. Returns (table, times (T,), T);
    the pose setting has T = 1 and a dummy time.
    """
    data = np.asarray(data, dtype=np.float64)
    if times is None:
        if data.ndim != 2:
            raise ValueError(f"pose data must be (P, D), got {data.shape}")
        return np.ascontiguousarray(data, dtype=np.float32), np.zeros(1, np.float32), 1
    times = np.asarray(times, dtype=np.float64)
    if data.ndim != 3 or data.shape[1] != times.shape[0]:
        raise ValueError(f"trajectories {data.shape} do not match {times.shape[0]} times")
    N, T, D = data.shape
    table = np.concatenate([data.reshape(N * T, D), np.tile(times, N)[:, None]], 1)
    return np.ascontiguousarray(table, dtype=np.float32), times.astype(np.float32), T


class SampleBuffers:
    """The sample table and the float32 buffers every sampler fills (one layout, read by the kernels).

    Per batch: xin (B, D[+1]) = (x_a, t_a), xb (B, D), tb (B, 0|1), eps (B, L);
    per curvature estimate: points (M, L[+1]) and steps (M, L).
    """

    def __init__(self, data: np.ndarray, times: np.ndarray | None, batch: int, latent_dim: int, curv_samples: int):
        self.table, self.times, self.T = sample_table(data, times)
        self.n_t = 0 if times is None else 1
        self.dim = self.table.shape[1] - self.n_t
        self.batch, self.latent_dim, self.m = batch, latent_dim, curv_samples
        f32 = np.float32
        self.xin = np.zeros((batch, self.dim + self.n_t), f32)
        self.xb = np.zeros((batch, self.dim), f32)
        self.tb = np.zeros((batch, self.n_t), f32)
        self.eps = np.zeros((batch, latent_dim), f32)
        self.points = np.zeros((curv_samples, latent_dim + self.n_t), f32)
        self.steps = np.zeros((curv_samples, latent_dim), f32)


class BatchSampler(SampleBuffers):
    """Every random draw of a training step, into preallocated float32 buffers (numpy).

    Trajectory setting: data (N, T, D) with times (T,); pose setting: (P, D)
    with times None (x_a = x_b, no time). One seeded numpy Generator drives
    everything. `curvvae.models.fused.CSampler` makes the same draws in C (its
    own random stream) and is used whenever the C library loads; this is the
    fallback where it cannot be built.
    """

    def __init__(self, data: np.ndarray, times: np.ndarray | None, batch: int, latent_dim: int,
                 curv_samples: int, seed: int):
        super().__init__(data, times, batch, latent_dim, curv_samples)
        self.rng = np.random.default_rng(seed)
        self.n_rows = self.table.shape[0]
        self._normals = np.zeros_like(self.points)

    def sample_batch(self) -> None:
        rng, B = self.rng, self.batch
        if self.n_t == 0:
            idx = rng.integers(self.n_rows, size=B)
            np.take(self.table, idx, axis=0, out=self.xin)
            self.xb[:] = self.xin
        else:
            # a demonstration, and two of its time indices a (encode) and b (decode)
            base = rng.integers(self.n_rows // self.T, size=B) * self.T
            a, b = rng.integers(self.T, size=B), rng.integers(self.T, size=B)
            np.take(self.table, base + a, axis=0, out=self.xin)
            self.xb[:] = self.table[base + b, : self.dim]
            self.tb[:, 0] = self.times[b]
        rng.standard_normal(out=self.eps, dtype=np.float32)

    def sample_curvature(self, z_noisy: np.ndarray, step: float, jitter: tuple[float, float],
                         cov_jitter: float) -> None:
        """Points from a Gaussian fitted to the batch's noisy embeddings (with their times, as
        in the authors' code) and steps of length step * U(jitter) uniform on the sphere."""
        emb = np.asarray(z_noisy, dtype=np.float64)
        if self.n_t:
            emb = np.concatenate([emb, self.xin[:, -1:].astype(np.float64)], 1)
        mean = emb.mean(0)
        centred = emb - mean
        cov = centred.T @ centred / max(len(emb) - 1, 1) + cov_jitter * np.eye(emb.shape[1])
        chol_t = np.linalg.cholesky(cov).T.astype(np.float32)
        self.rng.standard_normal(out=self._normals, dtype=np.float32)
        np.matmul(self._normals, chol_t, out=self.points)
        self.points += mean.astype(np.float32)
        radius = step * self.rng.uniform(*jitter)
        while True:
            self.rng.standard_normal(out=self.steps, dtype=np.float32)
            norm = np.sqrt(np.einsum("ij,ij->i", self.steps, self.steps))[:, None]
            if np.all(norm > 0):  # an exact zero has no direction: draw again, as the authors do
                break
        self.steps *= radius / norm
