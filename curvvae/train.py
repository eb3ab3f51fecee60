"""Training: batches of demonstration pairs in, a trained VAE and its loss curve out.

The two data settings of the paper:
  * "trajectory": pick a demonstration and two time indices a, b; encode
    (x_a, t_a), decode the noisy embedding at t_b, compare with x_b;
  * "pose": all poses of all demonstrations as a point cloud (Fig. 4).

Every random draw of a run comes from one seeded sampler (the C sampler,
`curvvae.models.fused.CSampler`, for both trainers), so a seed gives the same
weights every time on a machine, and on machines of the same instruction-set
level (other levels differ by rounding). The step runs in the fused C trainer
(`curvvae.models.fused`) when the model has the paper's single hidden layer
(fused="auto"; the choice depends on the model only), and through autograd
and torch's Adam for other architectures or with fused="off"; both compute
the same losses (tested) from the same batches.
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
from curvvae.sampling import SampleBuffers


@dataclass
class TrainConfig:
    """Optimisation settings. Defaults are the paper's trajectory model (section IV-C)."""

    batches: int = 3000
    batch_size: int = 256
    lr: float = 1e-3  # Adam; the paper does not state it for the trajectory model
    seed: int = 0
    fused: str = "auto"  # "auto": the fused C trainer where the architecture allows; "on": require it; "off": autograd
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


def _autograd_recon(model: VAE, s: SampleBuffers):
    """recon and KL terms through autograd for the sampler's current batch; z_noisy as numpy."""
    xin = torch.from_numpy(s.xin)
    x_a, t_a = (xin, None) if s.n_t == 0 else (xin[:, :-1], xin[:, -1])
    t_b = None if s.n_t == 0 else torch.from_numpy(s.tb[:, 0])
    mu, logvar = model.encode(x_a, t_a)
    z = mu + (0.5 * logvar).exp() * torch.from_numpy(s.eps)
    recon = reconstruction_loss(model.decode(z, t_b), torch.from_numpy(s.xb))
    return recon, kl_term(mu, logvar), z.detach().numpy()


def _autograd_curvature(model: VAE, s: SampleBuffers) -> torch.Tensor:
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

    data/times as in `curvvae.sampling.SampleBuffers`; model_config.time_input must match the setting.
    NativeUnavailable where the native kernels (the sampler, the fused trainer) are not built.
    """
    mc, tc = model_config, train_config
    if mc.time_input != (times is not None):
        raise ValueError("time_input=True needs trajectories with times; the pose model takes (P, D) points")
    if data.shape[-1] != mc.data_dim:
        raise ValueError(f"data has {data.shape[-1]} pose dimensions, the model expects {mc.data_dim}")
    torch.manual_seed(tc.seed)  # parameter initialisation
    model = VAE(mc)
    use_fused = tc.fused != "off" and fused_kernels.supports(model)
    if tc.fused == "on" and not use_fused:
        raise ValueError(f"fused training requested (fused='on') but unusable: {fused_kernels.unsupported_reason()}")
    sampler = fused_kernels.CSampler(data, times, tc.batch_size, mc.latent_dim, mc.curv_samples, tc.seed)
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
        sampler.close()
    seconds = time.perf_counter() - t0
    final = {k: curve[k][-1] for k in names}
    return TrainResult(model=model.eval(), curve=curve, seconds=seconds, fused=fused is not None, final=final)
