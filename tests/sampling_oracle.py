"""The training draws in numpy: the readable statement of what `curvvae.models.fused.CSampler` draws in C.

A test oracle only: nothing shipped uses it (training draws through the C sampler, so one seed gives
the same batches everywhere). It fills the same `SampleBuffers` from its own numpy Generator, so
the tests can hold both samplers to the same properties and feed either to the autograd losses.
"""

from __future__ import annotations

import numpy as np

from curvvae.sampling import SampleBuffers


class BatchSampler(SampleBuffers):
    """Every random draw of a training step, into preallocated float32 buffers (numpy).

    Trajectory setting: data (N, T, D) with times (T,); pose setting: (P, D)
    with times None (x_a = x_b, no time). One seeded numpy Generator drives
    everything (another stream than the C sampler's).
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
