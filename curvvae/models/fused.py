"""The paper's training step (one-hidden-layer VAE) as one call into C, and its trajectory decoder.

On a small CPU the step is memory- and overhead-bound, not FLOP-bound: the
curvature term evaluates the decoder at z, z+h, z-h for 512 samples, and
autograd writes and re-reads several (3 x 512) x 1000 activation tensors;
the small reconstruction graph and the optimizer are dominated by per-op
overhead. `_fused_vae.c` instead visits each sample's hidden units in
registers, forward then backward, and accumulates the exact gradients of

  recon + beta * KL        (`recon_fused`)      and
  gamma * curvature        (`curv_fused`)

as written in `curvvae.models.vae` (the tests compare both against autograd
in float64), then sums them and takes torch.optim.Adam's step, with rows
split across persistent worker threads. Python makes one call per batch.

  CSampler      every random draw of a training step (batches, noise, curvature points),
                from its own seeded generator; both trainers draw through it
  FusedTrainer  weights, Adam state and the step; `export()` writes the
                weights back into the torch model
  GridDecoder   every latent at every time, for a trained trajectory VAE

The C is an extension module compiled when the project is installed (setup.py). Where it is
missing, the first use raises `curvvae.native.NativeUnavailable` naming it: training and
trajectory decoding need it, there is no slower stand-in.

Instruction sets. The kernels are written with GCC vector extensions, 8 floats wide: a 256-bit
register on an AVX2 CPU, two 128-bit SSE halves on a baseline x86-64 one. So setup.py builds the
one C file up to three times on x86-64: the baseline module `_fused_vae` (runs everywhere), and
`_fused_vae_v3` (-march=x86-64-v3: AVX2 + FMA) and `_fused_vae_v4` (-march=x86-64-v4: AVX-512,
whose 32 vector registers hold the decoder's 21 accumulators), and this module imports the
highest level the CPU runs, asked of the baseline module (`cpu_runs`, GCC's
`__builtin_cpu_supports`, which also checks that the OS saves the wide registers). Other
architectures get the baseline module only. Separate modules rather than GCC's target_clones:
each is a plain build with one set of flags, so what a test imports is exactly what runs, and the
tests can run every variant on the same inputs (tests/models/test_fused.py compares them). What
is installed therefore does not depend on the build host: a level computes the same everywhere.

Rounding. By default each thread owns its gradient accumulators, summed in a fixed order, so a seed
repeats exactly on the same variant and thread count; other levels and thread counts differ by
rounding (FMA contraction, the order of the sums), which training amplifies. Deterministic mode
(`CSampler(deterministic=True)`, and the trainer that draws through it) computes the same bits on
every variant and on any number of threads: no multiply-add contraction in its functions, no libm
functions that differ by CPU, IEEE-754's default floating-point environment, and the batch's sums
over `DETERMINISTIC_PARTS` fixed parts of the rows added in a fixed tree (_fused_vae.c says how). It
costs some speed (docs/benchmarks.md) and uses at most that many threads.
"""

from __future__ import annotations

import functools
import os
from types import ModuleType

import numpy as np
import torch
from torch import nn

from curvvae import native
from curvvae.sampling import SampleBuffers

_BASELINE = "curvvae.models._fused_vae"
# (module, the -march level it is built for), best first; setup.py builds them on x86-64
VARIANTS = (("curvvae.models._fused_vae_v4", "x86-64-v4"), ("curvvae.models._fused_vae_v3", "x86-64-v3"))
_WHAT = "training and decoding a VAE (the fused kernels)"


@functools.cache
def kernels(variant: str | None = None) -> ModuleType:
    """The native module: the best build this CPU runs, or the named one ("baseline", "x86-64-v3", ...).

    NativeUnavailable when it is not built, or when this CPU cannot run the named one."""
    base = native.require(_BASELINE, _WHAT)
    if variant in (None, "baseline"):
        best = next((name for name, level in VARIANTS if base.cpu_runs(level)), None) if variant is None else None
        # a CPU that runs a level is an x86-64 one, where setup.py builds every level
        return base if best is None else native.require(best, _WHAT)
    for name, level in VARIANTS:
        if variant == level:
            if not base.cpu_runs(level):
                raise native.NativeUnavailable(f"{_WHAT}: this CPU does not run the {level} build ({name})")
            return native.require(name, _WHAT)
    raise ValueError(f"unknown kernel variant {variant!r}; expected 'baseline' or one of "
                     f"{[level for _, level in VARIANTS]}")


def variant() -> str:
    """The instruction-set level the kernels run at on this machine ("baseline", "x86-64-v3", ...)."""
    return kernels().VARIANT


class CSampler(SampleBuffers):
    """Every random draw of a training step (`curvvae.sampling` says which), in C, into the
    buffers of `SampleBuffers`. One seeded generator (xoshiro256**) drives everything.
    """

    def __init__(self, data: np.ndarray, times: np.ndarray | None, batch: int, latent_dim: int,
                 curv_samples: int, seed: int, *, variant: str | None = None, deterministic: bool = False):
        """deterministic: the same draws, and through a FusedTrainer the same weights, bit for bit on every
        variant and thread count (the module docstring says how)."""
        self.lib = kernels(variant)
        self.deterministic = bool(deterministic)
        super().__init__(data, times, batch, latent_dim, curv_samples)
        self.handle = self.lib.sampler_new(
            table=self.table, times=self.times, T=self.T, dim=self.dim, n_t=self.n_t, batch=batch,
            latent_dim=latent_dim, curv_samples=curv_samples, xin=self.xin, xb=self.xb, tb=self.tb, eps=self.eps,
            points=self.points, steps=self.steps, seed=seed & (2**64 - 1), deterministic=self.deterministic)

    def sample_batch(self) -> None:
        self.lib.sampler_batch(self.handle)

    def sample_curvature(self, z_noisy: np.ndarray, step: float, jitter: tuple[float, float],
                         cov_jitter: float) -> None:
        """FloatingPointError when the embeddings' fitted covariance is not positive definite."""
        z = np.ascontiguousarray(z_noisy, dtype=np.float32)
        self.lib.sampler_curvature(sampler=self.handle, z_noisy=z, step=step, jitter_lo=jitter[0], jitter_hi=jitter[1],
                                   cov_jitter=cov_jitter)

    def close(self) -> None:
        """Free the generator's state now (otherwise when the sampler is garbage-collected)."""
        self.lib.sampler_close(self.handle)


def _one_hidden_layer(seq: nn.Module) -> bool:
    return (isinstance(seq, nn.Sequential) and len(seq) == 3 and isinstance(seq[0], nn.Linear)
            and isinstance(seq[1], nn.ReLU) and isinstance(seq[2], nn.Linear))


def supports(model) -> bool:
    """Whether the fused kernels can train (and decode) this VAE: the paper's architecture and similar.

    A property of the model alone (NativeUnavailable where the kernels are not built)."""
    c, lib = model.config, kernels()
    return (_one_hidden_layer(model.encoder) and _one_hidden_layer(model.decoder)
            and c.hidden[0] % lib.VECTOR_WIDTH == 0
            and max(c.data_dim + c.time_dim, 2 * c.latent_dim, c.latent_dim + c.time_dim) <= lib.MAX_DIM)


def unsupported_reason() -> str:
    lib = kernels()
    return ("the fused kernels need encoder and decoder of the form Linear -> ReLU -> Linear, a hidden width "
            f"that is a multiple of {lib.VECTOR_WIDTH} and at most {lib.MAX_DIM} inputs/outputs")


class GridDecoder:
    """Every latent at every time, z (K, L) x t (n,) -> (K, n, D), for a trained trajectory VAE.

    The model server's hot path: one C call, no torch dispatch. Weights are copied once
    (they never change after an artifact is loaded).
    """

    def __init__(self, model, *, variant: str | None = None):
        c = model.config
        if not (supports(model) and c.time_input):
            raise ValueError("GridDecoder needs a one-hidden-layer trajectory VAE")
        self._lib = kernels(variant)
        first, last = model.decoder[0], model.decoder[2]
        L = c.latent_dim
        w = first.weight.detach().numpy()
        self._wz_t = np.ascontiguousarray(w[:, :L].T, dtype=np.float32)
        self._wt = np.ascontiguousarray(w[:, L], dtype=np.float32)
        self._b1 = np.ascontiguousarray(first.bias.detach().numpy(), dtype=np.float32)
        self._w2 = np.ascontiguousarray(last.weight.detach().numpy(), dtype=np.float32)
        self._b2 = np.ascontiguousarray(last.bias.detach().numpy(), dtype=np.float32)
        self._dims = (L, c.hidden[0], c.data_dim)
        self._weights = (self._wz_t, self._wt, self._b1, self._w2, self._b2)
        self._handle = self._lib.decoder_new(latent_dim=L, hidden=c.hidden[0], out_dim=c.data_dim, wz_t=self._wz_t,
                                             wt=self._wt, b1=self._b1, w2=self._w2, b2=self._b2)
        self._decode = self._lib.decode

    def __call__(self, z: np.ndarray, t: np.ndarray, metric: np.ndarray | None = None) -> np.ndarray:
        """Normalised outputs; with `metric` (see `metric_params`) metric poses, as LatentModel.to_metric."""
        out, _ = self.decode(np.ascontiguousarray(z, dtype=np.float64), np.ascontiguousarray(t, dtype=np.float32),
                             metric)
        return out

    def decode(self, z: np.ndarray, t32: np.ndarray, metric: np.ndarray | None) -> tuple[np.ndarray, bool]:
        """`__call__` for arrays already in the kernel's types: z C-contiguous float64 (K, L), t32 C-contiguous
        float32 (n,). Also says whether every output is finite (checked in the same C call)."""
        out = np.empty((len(z), len(t32), self._dims[2]), np.float64)  # de-normalised in double
        return out, self._decode(decoder=self._handle, z=z, t=t32, out=out, metric=metric)

    @staticmethod
    def metric_params(scale: np.ndarray, mean: np.ndarray, quat: slice | None, reference: np.ndarray | None):
        """Packed de-normalisation for __call__: scale (D), mean (D), quaternion index (-1: none), reference (4)."""
        ref = np.zeros(4) if reference is None else np.asarray(reference, dtype=np.float64)
        q = -1.0 if quat is None else float(quat.start)
        return np.ascontiguousarray(np.concatenate([scale, mean, [q], ref]), dtype=np.float64)


def to_metric(x_norm: np.ndarray, metric: np.ndarray) -> np.ndarray:
    """Normalised poses (..., D) -> metric poses, a new float64 array: x / scale + mean, a quaternion
    renormalised and put in its reference's hemisphere (`metric` as GridDecoder.metric_params packs
    them). The one implementation of the de-normalisation: GridDecoder runs it in its own pass."""
    x = np.array(x_norm, dtype=np.float64, order="C")  # always a copy: the caller's array is left alone
    kernels().to_metric(x=x, metric=metric)
    return x


SCREEN_FAR, SCREEN_OUTSIDE = 1, 2  # latent_screen's flag bits


def latent_screen_stats(mean: np.ndarray, prec: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Packed latent statistics for `latent_screen`: mean (L), precision (L, L), min (L), max (L)."""
    return np.ascontiguousarray(np.concatenate([np.ravel(mean), np.ravel(prec), np.ravel(lo), np.ravel(hi)]),
                                dtype=np.float64)


def latent_screen(z: np.ndarray, stats: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Where latents (K, L) lie against a model's latent statistics (`latent_screen_stats`), in one C pass:
    each one's Mahalanobis distance sqrt(max(d' P d, 0)), d = z - mean; flag bits per latent (`SCREEN_FAR`:
    the distance exceeds `limit`; `SCREEN_OUTSIDE`: some entry lies outside [min, max]); and how many
    latents have a flag."""
    z = np.ascontiguousarray(z, dtype=np.float64)
    dist, flags = np.empty(len(z)), np.empty(len(z), np.uint8)
    flagged = kernels().screen(z=z, stats=stats, limit=float(limit), dist=dist, flags=flags)
    return dist, flags, flagged


class FusedTrainer:
    """Weights, Adam state and the whole training step of a one-hidden-layer VAE, in C.

    The weights are copied in at construction and live here (first-layer
    weights transposed, as the kernels stream over hidden units) until
    `export()` writes them back into the torch model. Runs on the sampler's kernel variant, in its
    mode: in deterministic mode on at most `DETERMINISTIC_PARTS` threads.
    """

    ADAM_BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults, which the autograd path uses
    ADAM_EPS = 1e-8

    def __init__(self, model, sampler: CSampler, lr: float, threads: int | None = None):
        if not supports(model):
            raise ValueError(unsupported_reason())
        lib = sampler.lib
        c = model.config
        self.model, self.sampler, self._lib = model, sampler, lib
        enc0, enc1, dec0, dec1 = model.encoder[0], model.encoder[2], model.decoder[0], model.decoder[2]
        self.params = [enc0.weight, enc0.bias, enc1.weight, enc1.bias, dec0.weight, dec0.bias, dec1.weight, dec1.bias]
        self._transposed = (0, 4)
        self._shapes = [tuple(reversed(p.shape)) if i in self._transposed else tuple(p.shape)
                        for i, p in enumerate(self.params)]
        sizes = [int(np.prod(sh)) for sh in self._shapes]
        self._offs = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        n = int(self._offs[-1])
        T = max(1, min(threads or len(os.sched_getaffinity(0)), lib.MAX_THREADS))
        parts = T  # gradient accumulators: one per thread, or one per fixed part of the batch
        if sampler.deterministic:
            T = min(T, lib.DETERMINISTIC_PARTS)
            parts = lib.DETERMINISTIC_PARTS
        self.w = np.zeros(n, np.float32)
        self._m1, self._m2 = np.zeros(n, np.float32), np.zeros(n, np.float32)
        self._acc = np.zeros((parts, n), np.float32)
        self._scratch = np.zeros((T, 4, c.hidden[0]), np.float32)
        self.z = np.zeros((sampler.batch, c.latent_dim), np.float32)
        self._out = np.zeros(3, np.float64)
        self._curv_sampling = np.array([c.curv_step, *c.curv_step_jitter, c.cov_jitter], np.float64)
        self.import_weights()
        self.handle = lib.trainer_new(
            sampler=sampler.handle, inputs=enc0.in_features, latent_dim=c.latent_dim, time_dim=c.time_dim,
            hidden=c.hidden[0], outputs=dec1.out_features, threads=T, beta=c.beta, gamma=c.gamma,
            div_eps=c.curv_div_eps, lr=lr, adam_b1=self.ADAM_BETAS[0], adam_b2=self.ADAM_BETAS[1],
            adam_eps=self.ADAM_EPS, weights=self.w, m1=self._m1, m2=self._m2, accumulators=self._acc,
            scratch=self._scratch, z=self.z)
        self.threads = lib.trainer_threads(self.handle)

    def _views(self, flat: np.ndarray) -> list[np.ndarray]:
        return [flat[self._offs[i]:self._offs[i + 1]].reshape(self._shapes[i]) for i in range(len(self.params))]

    @torch.no_grad()
    def import_weights(self) -> None:
        for i, (view, p) in enumerate(zip(self._views(self.w), self.params)):
            src = p.detach().numpy()
            view[...] = src.T if i in self._transposed else src

    @torch.no_grad()
    def export(self) -> None:
        """Write the trained weights back into the torch model."""
        for i, (view, p) in enumerate(zip(self._views(self.w), self.params)):
            p.copy_(torch.from_numpy(view.T.copy() if i in self._transposed else view.copy()))

    def step(self) -> tuple[float, float, float]:
        """Sample a batch, compute every loss term and its gradients, take an Adam step.

        Returns (reconstruction, KL, curvature penalty), batch means, unweighted. FloatingPointError
        when the batch's noisy embeddings have a degenerate covariance.
        """
        self._lib.trainer_step(trainer=self.handle, curv_sampling=self._curv_sampling, out=self._out)
        return float(self._out[0]), float(self._out[1]), float(self._out[2])

    # --- the step's parts, for tests and inspection (no optimizer step) --------------------------
    def recon(self) -> tuple[float, float, np.ndarray]:
        """Mean squared error and mean KL of the sampler's current batch; the noisy embeddings."""
        out = np.zeros(2, np.float64)
        self._lib.trainer_recon(trainer=self.handle, out=out)
        return float(out[0]), float(out[1]), self.z

    def curvature(self) -> float:
        """gamma * curvature penalty at the sampler's current points."""
        return self._lib.trainer_curvature(self.handle)

    def gradients(self) -> list[torch.Tensor]:
        """Gradients accumulated since the last step, in torch's layout; resets them."""
        flat = np.zeros_like(self.w)
        self._lib.trainer_gradients(trainer=self.handle, out=flat)
        return [torch.from_numpy(v.T.copy() if i in self._transposed else v.copy())
                for i, v in enumerate(self._views(flat))]

    def close(self) -> None:
        """Stop the trainer's threads now (otherwise when it is garbage-collected)."""
        self._lib.trainer_close(self.handle)
