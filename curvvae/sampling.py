"""Where a training step's random draws come from: batches of pairs and curvature points.

Trajectory setting: pick a demonstration and two of its time indices a, b
(encode (x_a, t_a), decode at t_b); pose setting: one pose (x_a = x_b, no
time). Then the reparameterisation noise, and, for the curvature term, points
from a Gaussian fitted to the batch's noisy embeddings and steps on a sphere.

`curvvae.models.fused.CSampler` makes the draws, in C, from one seeded
generator, into the buffers of `SampleBuffers`; both trainers (fused and
autograd) draw through it, so a seed gives the same draws on every machine
(the same batches; the normals and curvature points up to rounding).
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
