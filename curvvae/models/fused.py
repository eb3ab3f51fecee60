"""The paper's training step (one-hidden-layer VAE) as one call into C.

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

  CSampler      the batch and curvature-point draws (same interface as
                curvvae.sampling.BatchSampler, its own generator)
  FusedTrainer  weights, Adam state and the step; `export()` writes the
                weights back into the torch model

The C file is compiled once per machine with the system C compiler and cached
(curvvae.native: CURVVAE_CACHE_DIR, default ~/.cache/curvvae). Where that is impossible
`available()` is False and training uses autograd and the numpy sampler.
Each thread owns its accumulators, summed in a fixed order, so a seed
repeats exactly on the same machine and thread count.
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

import numpy as np
import torch
from torch import nn

from curvvae import native
from curvvae.sampling import SampleBuffers

_SOURCE = Path(__file__).with_name("_fused_vae.c")
_FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-fassociative-math", "-fno-signed-zeros",
          "-fno-trapping-math", "-pthread"]
MAX_DIM = 64  # the kernels keep per-row vectors on the stack
VECTOR_WIDTH = 8  # VW in the C file: the hidden width must be a multiple of it
MAX_THREADS = 64
_I, _P, _D = ctypes.c_int, ctypes.c_void_p, ctypes.c_double


_LIB = native.Library(_SOURCE, _FLAGS, {  # the loss kernels (recon_fused, curv_fused) are only called from C
    "fused_vector_width": (_I, []),
    "sampler_new": (_P, [_P, _P] + [_I] * 7 + [_P] * 6 + [ctypes.c_uint64]),
    "sampler_free": (None, [_P]),
    "sampler_batch": (None, [_P]),
    "sampler_curvature": (_I, [_P, _P, _D, _D, _D, _D]),
    "trainer_new": (_P, [_P] * 9),
    "trainer_free": (None, [_P]),
    "trainer_threads": (_I, [_P]),
    "trainer_recon": (None, [_P, _P]),
    "trainer_curvature": (_D, [_P]),
    "trainer_gradients": (None, [_P, _P]),
    "trainer_step": (_I, [_P, _P, _P]),
    "decode_grid": (None, [_I] * 5 + [_P] * 10),
}, check=lambda lib: None if lib.fused_vector_width() == VECTOR_WIDTH else
    f"kernel vector width {lib.fused_vector_width()} != {VECTOR_WIDTH}")


def _load():
    """Compile (once, cached) and load the library; None when impossible (`unavailable_reason()`)."""
    return _LIB.get()


def available() -> bool:
    return _load() is not None


def unavailable_reason() -> str | None:
    return _LIB.error


def _ptr(a: np.ndarray) -> int:
    assert a.flags.c_contiguous and a.dtype == np.float32
    return a.ctypes.data


class CSampler(SampleBuffers):
    """The batch and curvature-point draws of `curvvae.sampling.BatchSampler`, in C.

    Same buffers and methods; its own random stream (xoshiro256**).
    """

    def __init__(self, data: np.ndarray, times: np.ndarray | None, batch: int, latent_dim: int,
                 curv_samples: int, seed: int):
        lib = _load()
        if lib is None:
            raise RuntimeError(f"fused kernels unavailable: {_LIB.error}")
        super().__init__(data, times, batch, latent_dim, curv_samples)
        self._lib = lib
        self.handle = lib.sampler_new(
            _ptr(self.table), _ptr(self.times), self.table.shape[0], self.T, self.dim, self.n_t, batch,
            latent_dim, curv_samples, _ptr(self.xin), _ptr(self.xb), _ptr(self.tb), _ptr(self.eps),
            _ptr(self.points), _ptr(self.steps), seed & (2**64 - 1))
        if not self.handle:
            raise ValueError(f"sampler: unsupported sizes (batch {batch}, latent {latent_dim}, "
                             f"{self.table.shape[0]} samples)")

    def sample_batch(self) -> None:
        self._lib.sampler_batch(self.handle)

    def sample_curvature(self, z_noisy: np.ndarray, step: float, jitter: tuple[float, float],
                         cov_jitter: float) -> None:
        z = np.ascontiguousarray(z_noisy, dtype=np.float32)
        if self._lib.sampler_curvature(self.handle, _ptr(z), step, jitter[0], jitter[1], cov_jitter) != 0:
            raise FloatingPointError("the batch's noisy embeddings have a degenerate covariance")

    def close(self) -> None:
        if self.handle:
            self._lib.sampler_free(self.handle)
            self.handle = None

    def __del__(self):
        self.close()


def _one_hidden_layer(seq: nn.Module) -> bool:
    return (isinstance(seq, nn.Sequential) and len(seq) == 3 and isinstance(seq[0], nn.Linear)
            and isinstance(seq[1], nn.ReLU) and isinstance(seq[2], nn.Linear))


def supports(model) -> bool:
    """Whether the fused trainer can train this VAE (the paper's architecture and similar)."""
    c = model.config
    return (_one_hidden_layer(model.encoder) and _one_hidden_layer(model.decoder)
            and c.hidden[0] % VECTOR_WIDTH == 0
            and max(c.data_dim + c.time_dim, 2 * c.latent_dim, c.latent_dim + c.time_dim) <= MAX_DIM)


class GridDecoder:
    """Every latent at every time, z (K, L) x t (n,) -> (K, n, D), for a trained trajectory VAE.

    The model server's hot path: one C call, no torch dispatch. Weights are copied once
    (they never change after an artifact is loaded).
    """

    def __init__(self, model):
        c = model.config
        if not (supports(model) and c.time_input):
            raise ValueError("GridDecoder needs a one-hidden-layer trajectory VAE")
        lib = _load()
        if lib is None:
            raise RuntimeError(f"fused kernels unavailable: {_LIB.error}")
        first, last = model.decoder[0], model.decoder[2]
        L = c.latent_dim
        w = first.weight.detach().numpy()
        self._wz_t = np.ascontiguousarray(w[:, :L].T, dtype=np.float32)
        self._wt = np.ascontiguousarray(w[:, L], dtype=np.float32)
        self._b1 = np.ascontiguousarray(first.bias.detach().numpy(), dtype=np.float32)
        self._w2 = np.ascontiguousarray(last.weight.detach().numpy(), dtype=np.float32)
        self._b2 = np.ascontiguousarray(last.bias.detach().numpy(), dtype=np.float32)
        self._dims = (L, c.hidden[0], c.data_dim)
        self._fn = lib.decode_grid
        # Fixed addresses, looked up once: ndarray.ctypes costs microseconds per call on the hot path.
        self._weights = [_ptr(a) for a in (self._wz_t, self._wt, self._b1, self._w2, self._b2)]

    def kernel(self) -> tuple[int, tuple[int, int, int], list[int]]:
        """(address of the C `decode_grid`, (L, H, D), addresses of its five weight arrays).

        For C code that runs the same kernel without a trip through Python (the model server's
        fast path). The addresses stay valid while this decoder is alive.
        """
        return ctypes.cast(self._fn, ctypes.c_void_p).value, self._dims, list(self._weights)

    def __call__(self, z: np.ndarray, t: np.ndarray, metric: np.ndarray | None = None) -> np.ndarray:
        """Normalised outputs; with `metric` (see `metric_params`) metric poses, as LatentModel.to_metric."""
        L, H, D = self._dims
        z32 = np.ascontiguousarray(z, dtype=np.float32)
        t32 = np.ascontiguousarray(t, dtype=np.float32)
        out = np.empty((z32.shape[0], t32.shape[0], D), np.float64)  # the de-normalisation runs in double
        # scratch per call: ctypes releases the GIL, so two callback threads may be in here at once
        scratch = np.empty(H, np.float32)
        self._fn(z32.shape[0], t32.shape[0], L, H, D, *self._weights, z32.ctypes.data, t32.ctypes.data,
                 out.ctypes.data, scratch.ctypes.data, None if metric is None else metric.ctypes.data)
        return out

    @staticmethod
    def metric_params(scale: np.ndarray, mean: np.ndarray, quat: slice | None, reference: np.ndarray | None):
        """Packed de-normalisation for __call__: scale (D), mean (D), quaternion index (-1: none), reference (4)."""
        ref = np.zeros(4) if reference is None else np.asarray(reference, dtype=np.float64)
        q = -1.0 if quat is None else float(quat.start)
        return np.ascontiguousarray(np.concatenate([scale, mean, [q], ref]), dtype=np.float64)


class FusedTrainer:
    """Weights, Adam state and the whole training step of a one-hidden-layer VAE, in C.

    The weights are copied in at construction and live here (first-layer
    weights transposed, as the kernels stream over hidden units) until
    `export()` writes them back into the torch model.
    """

    ADAM_BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults, which the autograd path uses
    ADAM_EPS = 1e-8

    def __init__(self, model, sampler: CSampler, lr: float, threads: int | None = None):
        if not supports(model):
            raise ValueError("the fused trainer needs encoder and decoder of the form Linear -> ReLU -> Linear, "
                             f"a hidden width that is a multiple of {VECTOR_WIDTH} and at most {MAX_DIM} "
                             "inputs/outputs")
        lib = _load()
        if lib is None:
            raise RuntimeError(f"fused kernels unavailable: {_LIB.error}")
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
        T = max(1, min(threads or len(os.sched_getaffinity(0)), MAX_THREADS))
        self.w = np.zeros(n, np.float32)
        self._m1, self._m2 = np.zeros(n, np.float32), np.zeros(n, np.float32)
        self._acc = np.zeros((T, n), np.float32)
        self._scratch = np.zeros((T, 4, c.hidden[0]), np.float32)
        self.z = np.zeros((sampler.batch, c.latent_dim), np.float32)
        self._out = np.zeros(3, np.float64)
        self._curv_sampling = np.array([c.curv_step, *c.curv_step_jitter, c.cov_jitter], np.float64)
        self.import_weights()
        dims = np.array([enc0.in_features, c.latent_dim, c.time_dim, c.hidden[0], dec1.out_features, T], np.int32)
        hyper = np.array([c.beta, c.gamma, c.curv_div_eps, lr, *self.ADAM_BETAS, self.ADAM_EPS], np.float32)
        self.handle = lib.trainer_new(sampler.handle, dims.ctypes.data, hyper.ctypes.data, _ptr(self.w),
                                      _ptr(self._m1), _ptr(self._m2), _ptr(self._acc), _ptr(self._scratch),
                                      _ptr(self.z))
        if not self.handle:
            raise ValueError("fused trainer: model and sampler sizes do not fit together")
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

        Returns (reconstruction, KL, curvature penalty), batch means, unweighted.
        """
        if self._lib.trainer_step(self.handle, self._curv_sampling.ctypes.data, self._out.ctypes.data) != 0:
            raise FloatingPointError("the batch's noisy embeddings have a degenerate covariance")
        return float(self._out[0]), float(self._out[1]), float(self._out[2])

    # --- the step's parts, for tests and inspection (no optimizer step) --------------------------
    def recon(self) -> tuple[float, float, np.ndarray]:
        """Mean squared error and mean KL of the sampler's current batch; the noisy embeddings."""
        self._lib.trainer_recon(self.handle, self._out.ctypes.data)
        return float(self._out[0]), float(self._out[1]), self.z

    def curvature(self) -> float:
        """gamma * curvature penalty at the sampler's current points."""
        return float(self._lib.trainer_curvature(self.handle))

    def gradients(self) -> list[torch.Tensor]:
        """Gradients accumulated since the last step, in torch's layout; resets them."""
        flat = np.zeros_like(self.w)
        self._lib.trainer_gradients(self.handle, _ptr(flat))
        return [torch.from_numpy(v.T.copy() if i in self._transposed else v.copy())
                for i, v in enumerate(self._views(flat))]

    def close(self) -> None:
        if self.handle:
            self._lib.trainer_free(self.handle)
            self.handle = None

    def __del__(self):
        self.close()
