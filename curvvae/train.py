"""Training: batches of demonstration pairs in, a trained VAE and its loss curve out.

The two data settings of the paper:
  * "trajectory": pick a demonstration and two time indices a, b; encode
    (x_a, t_a), decode the noisy embedding at t_b, compare with x_b;
  * "pose": all poses of all demonstrations as a point cloud (Fig. 4).

Every random draw comes from one seeded torch.Generator, so the same seed on
the same machine gives the same weights. The curvature term runs in the fused
kernel (`curvvae.models.fused`) when the decoder has the paper's single hidden
layer and a C compiler exists, and through autograd otherwise; both compute
the same loss (tested).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from curvvae.models.fused import FusedVAEStep
from curvvae.models.vae import (VAE, VAEConfig, curvature_penalty, fitted_gaussian_samples, kl_term,
                                reconstruction_loss, sphere_steps)


@dataclass
class TrainConfig:
    """Optimisation settings. Defaults are the paper's trajectory model (section IV-C)."""

    batches: int = 3000
    batch_size: int = 256
    lr: float = 1e-3  # Adam; the paper does not state it for the trajectory model
    seed: int = 0
    fused: str = "auto"  # "auto": fused curvature kernel when possible; "on": require it; "off": autograd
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


class PairSampler:
    """Draws (x_a, t_a, x_b, t_b) batches from normalised demonstrations.

    trajectories: (N, T, D) with times (T,) gives the trajectory setting;
    a (P, D) array with times None gives the pose setting (x_a = x_b, no time).
    """

    def __init__(self, data: np.ndarray, times: np.ndarray | None, generator: torch.Generator):
        self.x = torch.as_tensor(np.asarray(data), dtype=torch.float32)
        self.t = None if times is None else torch.as_tensor(np.asarray(times), dtype=torch.float32)
        self.gen = generator
        if self.t is not None and (self.x.ndim != 3 or self.x.shape[1] != self.t.shape[0]):
            raise ValueError(f"trajectories {tuple(self.x.shape)} do not match {self.t.shape[0]} times")
        if self.t is None and self.x.ndim != 2:
            raise ValueError(f"pose data must be (P, D), got {tuple(self.x.shape)}")

    def sample(self, batch: int):
        if self.t is None:
            idx = torch.randint(self.x.shape[0], (batch,), generator=self.gen)
            x = self.x[idx]
            return x, None, x, None
        n, T, _ = self.x.shape
        traj = torch.randint(n, (batch,), generator=self.gen)
        a = torch.randint(T, (batch,), generator=self.gen)
        b = torch.randint(T, (batch,), generator=self.gen)
        return self.x[traj, a], self.t[a], self.x[traj, b], self.t[b]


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


def train_vae(model_config: VAEConfig, train_config: TrainConfig, data: np.ndarray, times: np.ndarray | None,
              progress: bool = True) -> TrainResult:
    """Train a CurvVAE (gamma > 0) or beta-VAE (gamma = 0) on normalised data.

    data/times as in PairSampler; model_config.time_input must match the setting.
    """
    mc, tc = model_config, train_config
    if mc.time_input != (times is not None):
        raise ValueError("time_input=True needs trajectories with times; the pose model takes (P, D) points")
    if data.shape[-1] != mc.data_dim:
        raise ValueError(f"data has {data.shape[-1]} pose dimensions, the model expects {mc.data_dim}")
    gen = torch.Generator().manual_seed(tc.seed)
    torch.manual_seed(tc.seed)  # parameter initialisation
    model = VAE(mc)
    sampler = PairSampler(data, times, gen)
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr, fused=True)  # fused: one kernel for all tensors

    fused = None
    if tc.fused != "off":
        if FusedVAEStep.supports(model) and FusedVAEStep.available():
            fused = FusedVAEStep(model)
        elif tc.fused == "on":
            raise RuntimeError("fused training step requested but unusable: "
                               + (FusedVAEStep.unavailable_reason() or "encoder/decoder are not Linear-ReLU-Linear"))

    names = ("total", "recon", "kl", "curvature")
    curve = {"batch": [], **{k: [] for k in names}}
    window = np.zeros(4)
    n_window = 0
    bar = Progress(tc.batches, enabled=progress)
    lo, hi = mc.curv_step_jitter
    # The fused kernels bring their own threads; torch's idle OpenMP workers would spin
    # against them on a small machine, and the remaining torch ops are tiny anyway.
    torch_threads = torch.get_num_threads()
    if fused is not None:
        torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        for step in range(1, tc.batches + 1):
            x_a, t_a, x_b, t_b = sampler.sample(tc.batch_size)
            eps = torch.randn(tc.batch_size, mc.latent_dim, generator=gen)
            if fused is None:
                opt.zero_grad(set_to_none=False)
                mu, logvar = model.encode(x_a, t_a)
                z_grad = mu + (0.5 * logvar).exp() * eps
                recon = reconstruction_loss(model.decode(z_grad, t_b), x_b)
                kl = kl_term(mu, logvar)
                main = recon + mc.beta * kl
                recon_v, kl_v, z_noisy = float(recon.detach()), float(kl.detach()), z_grad.detach()
            else:
                fused.zero_grads()
                recon_v, kl_v, z_noisy = fused.recon(x_a, t_a, x_b, t_b, eps, mc.beta)
            curv_value = 0.0
            if mc.gamma > 0:
                # Where to measure curvature: a Gaussian fitted to this batch's noisy embeddings
                # (with their times, as in the authors' code); a fresh U(lo, hi) step radius.
                emb = z_noisy if t_a is None else torch.cat([z_noisy, t_a[:, None]], 1)
                points = fitted_gaussian_samples(emb, mc.curv_samples, mc.cov_jitter, gen)
                radius = mc.curv_step * (lo + (hi - lo) * float(torch.rand((), generator=gen)))
                h = sphere_steps(mc.curv_samples, mc.latent_dim, radius, gen)
                if fused is None:
                    tc_points = points[:, mc.latent_dim:] if mc.time_input else None
                    curv = curvature_penalty(model.decode, points[:, :mc.latent_dim], h, tc_points, mc.curv_div_eps)
                    main = main + mc.gamma * curv
                    curv_value = float(curv.detach())
                else:
                    curv_value = fused.curvature(points, h, mc.gamma, mc.curv_div_eps) / mc.gamma
            if fused is None:
                main.backward()
            else:
                fused.write_grads()
            opt.step()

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
            fused.close()
            torch.set_num_threads(torch_threads)
    seconds = time.perf_counter() - t0
    final = {k: curve[k][-1] for k in names}
    return TrainResult(model=model.eval(), curve=curve, seconds=seconds, fused=fused is not None, final=final)
