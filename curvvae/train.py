"""Training: batches of demonstration pairs in, a trained VAE and its loss curve out.

The two data settings of the paper:
  * "trajectory": pick a demonstration and two time indices a, b; encode
    (x_a, t_a), decode the noisy embedding at t_b, compare with x_b;
  * "pose": all poses of all demonstrations as a point cloud (Fig. 4).

Every random draw of a run comes from one seeded sampler (the C sampler,
`curvvae.models.fused.CSampler`, for both trainers), so a seed gives the same
weights every time on a machine with the same number of cores, and on machines
of the same instruction-set level; other levels and core counts differ by
rounding. With `TrainConfig(deterministic=True)` the fused trainer gives the
same weights bit for bit on every CPU and any number of cores (the parameters
are initialised from integer draws by IEEE-754 operations alone, and the
kernels run in their deterministic mode, `curvvae.models.fused`); the autograd
trainer then runs torch on one thread with its deterministic algorithms, which
repeats across core counts on one machine but not across CPUs, whose torch
kernels differ. The step runs in the fused C trainer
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
    deterministic: bool = False  # the same weights bit for bit on every CPU and core count (module docstring)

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
        if not isinstance(self.deterministic, bool):
            raise ValueError(f"deterministic must be true or false, got {self.deterministic!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrainResult:
    model: VAE
    curve: dict  # batch, total, recon, kl, curvature: lists, one entry per log window
    seconds: float
    fused: bool
    final: dict = field(default_factory=dict)  # last window's loss terms
    kernel_variant: str | None = None  # the fused kernels' build that ran ("baseline", "x86-64-v3", ...)
    threads: int | None = None  # the step's threads: the fused trainer's, or torch's on the autograd path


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


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64's output function over an array of uint64 counters (wrapping arithmetic)."""
    z = x + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@torch.no_grad()
def portable_init(model: torch.nn.Module, seed: int) -> None:
    """Every nn.Linear's weight and bias drawn from U(-1/sqrt(fan_in), 1/sqrt(fan_in)), torch's default
    distribution, computed the same to the bit on every machine: integer draws (SplitMix64 over a counter,
    one stream per tensor), then IEEE-754 operations that each round once (torch's own initialisation
    runs kernels picked by CPU, which may fuse a multiply and an add)."""
    key = _splitmix64(np.array([seed & (2**64 - 1)], dtype=np.uint64))
    stream = 0
    for module in model.modules():
        if not isinstance(module, torch.nn.Linear):
            if any(True for _ in module.parameters(recurse=False)):
                raise ValueError(f"portable_init initialises nn.Linear layers only, not {type(module).__name__}")
            continue
        bound = 1.0 / math.sqrt(module.in_features)
        for p in (module.weight, module.bias):
            if p is None:
                continue
            stream += 1
            counters = _splitmix64(key + np.uint64(stream)) + np.arange(p.numel(), dtype=np.uint64) * _GOLDEN
            u = (_splitmix64(counters) >> np.uint64(11)).astype(np.float64) * 2.0**-53  # exact: [0, 1)
            w = ((2.0 * u - 1.0) * bound).astype(np.float32)  # 2u - 1 is exact; one rounding each after
            p.copy_(torch.from_numpy(w.reshape(tuple(p.shape))))


def train_vae(model_config: VAEConfig, train_config: TrainConfig, data: np.ndarray, times: np.ndarray | None,
              progress: bool = True, *, variant: str | None = None, threads: int | None = None) -> TrainResult:
    """Train a CurvVAE (gamma > 0) or beta-VAE (gamma = 0) on normalised data.

    data/times as in `curvvae.sampling.SampleBuffers`; model_config.time_input must match the setting.
    variant: the fused kernels' build ("baseline", "x86-64-v3", ...; None: the best this CPU runs);
    threads: the fused trainer's threads (None: every core this process may run on). In deterministic
    mode neither changes the weights. NativeUnavailable where the native kernels (the sampler, the fused
    trainer) are not built.
    """
    mc, tc = model_config, train_config
    if mc.time_input != (times is not None):
        raise ValueError("time_input=True needs trajectories with times; the pose model takes (P, D) points")
    if data.shape[-1] != mc.data_dim:
        raise ValueError(f"data has {data.shape[-1]} pose dimensions, the model expects {mc.data_dim}")
    torch.manual_seed(tc.seed)  # parameter initialisation
    model = VAE(mc)
    if tc.deterministic:
        portable_init(model, tc.seed)
    use_fused = tc.fused != "off" and fused_kernels.supports(model)
    if tc.fused == "on" and not use_fused:
        raise ValueError(f"fused training requested (fused='on') but unusable: {fused_kernels.unsupported_reason()}")
    sampler = fused_kernels.CSampler(data, times, tc.batch_size, mc.latent_dim, mc.curv_samples, tc.seed,
                                     variant=variant, deterministic=tc.deterministic)
    fused = fused_kernels.FusedTrainer(model, sampler, tc.lr, threads=threads) if use_fused else None
    opt = None if use_fused else torch.optim.Adam(model.parameters(), lr=tc.lr)
    torch_state = (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled())
    if tc.deterministic and not use_fused:  # one thread: torch's sums then do not depend on the core count
        torch.set_num_threads(1)
        torch.use_deterministic_algorithms(True)
    ran_on = (sampler.lib.VARIANT, fused.threads if fused is not None else torch.get_num_threads())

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
        if tc.deterministic and not use_fused:
            torch.set_num_threads(torch_state[0])
            torch.use_deterministic_algorithms(torch_state[1])
    seconds = time.perf_counter() - t0
    final = {k: curve[k][-1] for k in names}
    return TrainResult(model=model.eval(), curve=curve, seconds=seconds, fused=fused is not None, final=final,
                       kernel_variant=ran_on[0], threads=ran_on[1])
