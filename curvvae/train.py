"""Training: batches of demonstration pairs in, a trained VAE and its loss curve out.

The two data settings of the paper:
  * "trajectory": pick a demonstration and two time indices a, b; encode
    (x_a, t_a), decode the noisy embedding at t_b, compare with x_b;
  * "pose": all poses of all demonstrations as a point cloud (Fig. 4).

Every random draw of a run comes from one seeded sampler, so the same seed on
the same machine gives the same weights. The step runs in the fused C trainer
(`curvvae.models.fused`) when the model has the paper's single hidden layer
and a C compiler exists, and through autograd and torch's Adam otherwise;
both compute the same losses (tested) from the same batches (the C sampler
serves both whenever the library loads; `BatchSampler` is the numpy
fallback).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from curvvae.models import fused as fused_kernels
from curvvae.models.vae import VAE, VAEConfig, curvature_penalty, kl_term, reconstruction_loss


@dataclass
class TrainConfig:
    """Optimisation settings. Defaults are the paper's trajectory model (section IV-C)."""

    batches: int = 3000
    batch_size: int = 256
    lr: float = 1e-3  # Adam; the paper does not state it for the trajectory model
    seed: int = 0
    fused: str = "auto"  # "auto": fused C trainer when possible; "on": require it; "off": autograd
    log_every: int = 25  # loss-curve resolution, in batches

    def __post_init__(self) -> None:
        if self.batches < 1:
            raise ValueError(f"batches must be >= 1, got {self.batches}")
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be >= 2, got {self.batch_size}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        if self.fused not in ("auto", "on", "off"):
            raise ValueError(f"fused must be auto, on or off, got {self.fused!r}")
        if self.log_every < 1:
            raise ValueError(f"log_every must be >= 1, got {self.log_every}")

    def to_dict(self) -> dict:
        return asdict(self)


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


class BatchSampler:
    """Every random draw of a training step, into preallocated float32 buffers (numpy).

    Trajectory setting: data (N, T, D) with times (T,); pose setting: (P, D)
    with times None (x_a = x_b, no time). One seeded numpy Generator drives
    everything. `curvvae.models.fused.CSampler` makes the same draws in C (its
    own random stream) and is used whenever the C library loads; this is the
    fallback where it cannot be built.

    Buffers per batch: xin (B, D[+1]) = (x_a, t_a), xb (B, D), tb (B, 0|1), eps (B, L);
    per curvature estimate: points (M, L[+1]) and steps (M, L).
    """

    def __init__(self, data: np.ndarray, times: np.ndarray | None, batch: int, latent_dim: int,
                 curv_samples: int, seed: int):
        self.rng = np.random.default_rng(seed)
        self.batch, self.latent_dim, self.m = batch, latent_dim, curv_samples
        self.table, self.times, self.T = sample_table(data, times)
        self.n_t = 0 if times is None else 1
        self.n_rows = self.table.shape[0]
        self.dim = self.table.shape[1] - self.n_t
        f32 = np.float32
        self.xin = np.zeros((batch, self.dim + self.n_t), f32)
        self.xb = np.zeros((batch, self.dim), f32)
        self.tb = np.zeros((batch, self.n_t), f32)
        self.eps = np.zeros((batch, latent_dim), f32)
        self.points = np.zeros((curv_samples, latent_dim + self.n_t), f32)
        self.steps = np.zeros((curv_samples, latent_dim), f32)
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


@dataclass
class TrainResult:
    model: VAE
    curve: dict  # batch, total, recon, kl, curvature: lists, one entry per log window
    seconds: float
    fused: bool
    final: dict = field(default_factory=dict)  # last window's loss terms


class Progress:
    """A one-line progress bar with the live loss terms (stderr; plain lines when not a terminal)."""

    def __init__(self, total: int, enabled: bool = True, stream=None):
        self.total, self.enabled = total, enabled
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()
        self._last_pct = -1

    def update(self, done: int, terms: dict) -> None:
        if not self.enabled:
            return
        pct = 100 * done // self.total
        if not self.tty and pct // 10 == self._last_pct // 10 and done != self.total:
            return  # in logs, one line per 10 %
        self._last_pct = pct
        width = 24
        fill = width * done // self.total
        rate = done / max(time.perf_counter() - self.t0, 1e-9)
        eta = (self.total - done) / max(rate, 1e-9)
        text = (f"[{'#' * fill}{'.' * (width - fill)}] {done}/{self.total} "
                + " ".join(f"{k} {v:.4g}" for k, v in terms.items())
                + f"  {rate:.0f} batch/s, eta {eta:.0f} s")
        self.stream.write(("\r" + text) if self.tty else text + "\n")
        if self.tty and done == self.total:
            self.stream.write("\n")
        self.stream.flush()


def _autograd_recon(model: VAE, s: BatchSampler):
    """recon and KL terms through autograd for the sampler's current batch; z_noisy as numpy."""
    xin = torch.from_numpy(s.xin)
    x_a, t_a = (xin, None) if s.n_t == 0 else (xin[:, :-1], xin[:, -1])
    t_b = None if s.n_t == 0 else torch.from_numpy(s.tb[:, 0])
    mu, logvar = model.encode(x_a, t_a)
    z = mu + (0.5 * logvar).exp() * torch.from_numpy(s.eps)
    recon = reconstruction_loss(model.decode(z, t_b), torch.from_numpy(s.xb))
    return recon, kl_term(mu, logvar), z.detach().numpy()


def _autograd_curvature(model: VAE, s: BatchSampler) -> torch.Tensor:
    pts = torch.from_numpy(s.points)
    L = s.latent_dim
    return curvature_penalty(model.decode, pts[:, :L], torch.from_numpy(s.steps),
                             pts[:, L:] if s.n_t else None, model.config.curv_div_eps)


def _autograd_step(model: VAE, opt: torch.optim.Optimizer, sampler) -> tuple[float, float, float]:
    """The straightforward step: the same losses through autograd, then torch's Adam."""
    mc = model.config
    sampler.sample_batch()
    opt.zero_grad(set_to_none=False)
    recon, kl, z_noisy = _autograd_recon(model, sampler)
    loss = recon + mc.beta * kl
    curv_value = 0.0
    if mc.gamma > 0:
        sampler.sample_curvature(z_noisy, mc.curv_step, mc.curv_step_jitter, mc.cov_jitter)
        curv = _autograd_curvature(model, sampler)
        loss = loss + mc.gamma * curv
        curv_value = float(curv.detach())
    loss.backward()
    opt.step()
    return float(recon.detach()), float(kl.detach()), curv_value


def train_vae(model_config: VAEConfig, train_config: TrainConfig, data: np.ndarray, times: np.ndarray | None,
              progress: bool = True) -> TrainResult:
    """Train a CurvVAE (gamma > 0) or beta-VAE (gamma = 0) on normalised data.

    data/times as in BatchSampler; model_config.time_input must match the setting.
    """
    mc, tc = model_config, train_config
    if mc.time_input != (times is not None):
        raise ValueError("time_input=True needs trajectories with times; the pose model takes (P, D) points")
    if data.shape[-1] != mc.data_dim:
        raise ValueError(f"data has {data.shape[-1]} pose dimensions, the model expects {mc.data_dim}")
    torch.manual_seed(tc.seed)  # parameter initialisation
    model = VAE(mc)
    use_fused = tc.fused != "off" and fused_kernels.supports(model) and fused_kernels.available()
    if tc.fused == "on" and not use_fused:
        raise ValueError("fused training requested (fused='on') but unusable: "
                         + (fused_kernels.unavailable_reason() or "encoder/decoder are not Linear-ReLU-Linear "
                            f"with a hidden width that is a multiple of {fused_kernels.VECTOR_WIDTH}"))
    # The C sampler whenever the library loads, so fused and autograd runs draw the same batches.
    Sampler = fused_kernels.CSampler if fused_kernels.available() else BatchSampler
    sampler = Sampler(data, times, tc.batch_size, mc.latent_dim, mc.curv_samples, tc.seed)
    fused = fused_kernels.FusedTrainer(model, sampler, tc.lr) if use_fused else None
    opt = None if use_fused else torch.optim.Adam(model.parameters(), lr=tc.lr)

    names = ("total", "recon", "kl", "curvature")
    curve = {"batch": [], **{k: [] for k in names}}
    window = np.zeros(4)
    n_window = 0
    bar = Progress(tc.batches, enabled=progress)
    t0 = time.perf_counter()
    try:
        for step in range(1, tc.batches + 1):
            if fused is not None:
                recon_v, kl_v, curv_value = fused.step()
            else:
                recon_v, kl_v, curv_value = _autograd_step(model, opt, sampler)

            total_v = recon_v + mc.beta * kl_v + mc.gamma * curv_value
            if not math.isfinite(total_v):
                raise FloatingPointError(f"training diverged at batch {step}: loss {total_v} "
                                         f"(recon {recon_v}, kl {kl_v}, curvature {curv_value}); try a lower --lr")
            window += (total_v, recon_v, kl_v, curv_value)
            n_window += 1
            if step % tc.log_every == 0 or step == tc.batches:
                avg = window / n_window
                curve["batch"].append(step)
                for k, v in zip(names, avg):
                    curve[k].append(float(v))
                bar.update(step, {"recon": avg[1], "kl": avg[2], "curv": avg[3]})
                window[:] = 0
                n_window = 0
    finally:
        if fused is not None:
            fused.export()
            fused.close()
    seconds = time.perf_counter() - t0
    final = {k: curve[k][-1] for k in names}
    return TrainResult(model=model.eval(), curve=curve, seconds=seconds, fused=fused is not None, final=final)
