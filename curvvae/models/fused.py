"""The paper's training step (one-hidden-layer VAE) as two fused C kernels.

On a small CPU the step is memory- and overhead-bound, not FLOP-bound: the
curvature term evaluates the decoder at z, z+h, z-h for 512 samples, and
autograd writes and re-reads several (3 x 512) x 1000 activation tensors;
the small reconstruction graph is dominated by per-op overhead. The kernels
in `_fused_curvature.c` instead visit each sample's hidden units in L1
scratch, forward then backward, and accumulate the exact gradients of

  recon + beta * KL        (`recon_fused`)      and
  gamma * curvature        (`curv_fused`)

as written in `curvvae.models.vae` (the tests compare both against autograd
in float64).

The C file is compiled once per machine with the system C compiler and cached
(CURVVAE_CACHE_DIR, default ~/.cache/curvvae). Where that is impossible
`available()` is False and training uses autograd. Rows are split across
threads (ctypes releases the GIL); each thread owns its accumulators, summed
in a fixed order, so results repeat exactly on the same machine.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from torch import nn

_SOURCE = Path(__file__).with_name("_fused_curvature.c")
_FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-fassociative-math", "-fno-signed-zeros",
          "-fno-trapping-math", "-shared", "-fPIC"]
MAX_DIM = 64  # the kernels keep per-row output vectors on the stack
VECTOR_WIDTH = 8  # VW in the C file: the hidden width must be a multiple of it
_lib = None
_lib_error: str | None = None
_F, _I, _P = ctypes.c_float, ctypes.c_int, ctypes.c_void_p


def _cache_dir() -> Path:
    return Path(os.environ.get("CURVVAE_CACHE_DIR", Path.home() / ".cache" / "curvvae"))


def _cpu_signature() -> str:
    # -march=native: a library built for one CPU must not be reused on another.
    try:
        text = Path("/proc/cpuinfo").read_text()
        flags = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    except OSError:
        flags = ""
    return platform.machine() + flags


def _load():
    """Compile (once, cached) and load the kernels; None, with _lib_error set, when impossible."""
    global _lib, _lib_error
    if _lib is not None or _lib_error is not None:
        return _lib
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        _lib_error = "no C compiler (cc/gcc) found"
        return None
    src = _SOURCE.read_bytes()
    key = hashlib.sha256(src + " ".join(_FLAGS).encode() + cc.encode() + _cpu_signature().encode()).hexdigest()[:16]
    out = _cache_dir() / f"fused_vae-{key}.so"
    if not out.exists():
        tmp = None
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
            os.close(fd)
            subprocess.run([cc, *_FLAGS, "-o", tmp, str(_SOURCE), "-lm"], check=True, capture_output=True, text=True)
            os.replace(tmp, out)  # atomic: a concurrent build never exposes a half-written library
        except (OSError, subprocess.CalledProcessError) as e:
            if tmp and os.path.exists(tmp):
                os.unlink(tmp)
            detail = getattr(e, "stderr", "") or str(e)
            _lib_error = f"compiling {_SOURCE.name} failed: {detail.strip()[:500]}"
            return None
    lib = ctypes.CDLL(str(out))
    lib.curv_fused.restype = ctypes.c_double
    lib.curv_fused.argtypes = [_I] * 5 + [_P] * 5 + [_F] * 2 + [_P] * 4
    lib.recon_fused.restype = ctypes.c_double
    lib.recon_fused.argtypes = [_I] * 7 + [_P] * 12 + [_F] + [_P] * 11
    if lib.fused_vector_width() != VECTOR_WIDTH:
        _lib_error = f"kernel vector width {lib.fused_vector_width()} != {VECTOR_WIDTH}"
        return None
    _lib = lib
    return lib


def _one_hidden_layer(seq: nn.Module) -> bool:
    return (isinstance(seq, nn.Sequential) and len(seq) == 3 and isinstance(seq[0], nn.Linear)
            and isinstance(seq[1], nn.ReLU) and isinstance(seq[2], nn.Linear))


class FusedVAEStep:
    """Loss terms and gradients of one training batch for a one-hidden-layer VAE.

    Reads the batch from a `curvvae.train.BatchSampler`'s buffers. Per batch:
    recon(beta) -> (sse_mean, kl_mean, z_noisy); curvature(gamma) -> gamma * penalty
    (after the sampler drew its points); write_grads() sets every .grad;
    refresh_weights() after the optimizer step. All pointers are fixed at
    construction, so a call costs one ctypes dispatch per thread.
    """

    def __init__(self, model, sampler, threads: int | None = None):
        if not self.supports(model):
            raise ValueError("the fused step needs encoder and decoder of the form Linear -> ReLU -> Linear, "
                             f"a hidden width that is a multiple of {VECTOR_WIDTH} and at most {MAX_DIM} "
                             "inputs/outputs")
        lib = _load()
        if lib is None:
            raise RuntimeError(f"fused kernels unavailable: {_lib_error}")
        c = model.config
        enc0, enc1, dec0, dec1 = model.encoder[0], model.encoder[2], model.decoder[0], model.decoder[2]
        self.params = [enc0.weight, enc0.bias, enc1.weight, enc1.bias, dec0.weight, dec0.bias, dec1.weight, dec1.bias]
        self.sampler = s = sampler
        n_lat, n_t, hidden = c.latent_dim, c.time_dim, c.hidden[0]
        n_ein, out_dim = enc0.in_features, dec1.out_features
        B, M = s.batch, s.m
        if s.xin.shape != (B, n_ein) or s.points.shape != (M, n_lat + n_t):
            raise ValueError("sampler buffers do not fit the model")
        self.threads = T = max(1, threads or len(os.sched_getaffinity(0)))
        self._pool = ThreadPoolExecutor(T - 1) if T > 1 else None

        # First-layer weights are read transposed (inputs x hidden): the kernels stream over hidden units.
        self._enc0_t = enc0.weight.detach().t().contiguous()
        self._dec0_t = dec0.weight.detach().t().contiguous()
        # One flat gradient buffer per thread, in the kernels' layout.
        self._shapes = [tuple(reversed(p.shape)) if i in (0, 4) else tuple(p.shape) for i, p in enumerate(self.params)]
        sizes = [int(torch.Size(sh).numel()) for sh in self._shapes]
        self._offs = [0]
        for n in sizes:
            self._offs.append(self._offs[-1] + n)
        self._acc = torch.zeros(T, self._offs[-1], dtype=torch.float32)
        self._total = torch.zeros(self._offs[-1], dtype=torch.float32)
        scratch = torch.zeros(T, 4, hidden, dtype=torch.float32)
        self._z = np.zeros((B, n_lat), np.float32)
        self._kl = (ctypes.c_double * T)()
        self._keep = [scratch]  # buffers whose addresses are baked into the argument lists

        def ptr(a, row=0):
            return a.data_ptr() + row * a.stride(0) * a.element_size() if isinstance(a, torch.Tensor) \
                else a.ctypes.data + row * a.strides[0]

        def grads(t):
            return [self._acc[t].data_ptr() + 4 * o for o in self._offs[:-1]]

        w = [ptr(self._enc0_t), ptr(enc0.bias), ptr(enc1.weight), ptr(enc1.bias),
             ptr(self._dec0_t), ptr(dec0.bias), ptr(dec1.weight), ptr(dec1.bias)]
        rb = [B * i // T for i in range(T + 1)]
        rm = [M * i // T for i in range(T + 1)]
        self._recon_args, self._curv_args = [], []
        for t in range(T):
            g = grads(t)
            self._recon_args.append([rb[t + 1] - rb[t], B, n_ein, n_lat, n_t, hidden, out_dim, *w,
                                     ptr(s.xin, rb[t]), ptr(s.tb, rb[t]), ptr(s.xb, rb[t]), ptr(s.eps, rb[t]),
                                     0.0, ptr(self._z, rb[t]), *g, ptr(scratch[t]),
                                     ctypes.byref(self._kl, t * ctypes.sizeof(ctypes.c_double))])
            self._curv_args.append([rm[t + 1] - rm[t], n_lat + n_t, n_lat, hidden, out_dim, w[4], w[5], w[6],
                                    ptr(s.points, rm[t]), ptr(s.steps, rm[t]), 0.0, float(c.curv_div_eps),
                                    g[4], g[5], g[6], ptr(scratch[t])])
        self._recon_fn, self._curv_fn = lib.recon_fused, lib.curv_fused
        self._batch, self._m = B, M

    @staticmethod
    def supports(model) -> bool:
        c = model.config
        return (_one_hidden_layer(model.encoder) and _one_hidden_layer(model.decoder)
                and c.hidden[0] % VECTOR_WIDTH == 0
                and max(c.data_dim + c.time_dim, 2 * c.latent_dim, c.latent_dim + c.time_dim) <= MAX_DIM)

    @staticmethod
    def available() -> bool:
        return _load() is not None

    @staticmethod
    def unavailable_reason() -> str | None:
        _load()
        return _lib_error

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def _run(self, fn, arg_lists) -> list[float]:
        # The calling thread takes the first block itself: one thread wake-up fewer per call.
        futures = [self._pool.submit(fn, *args) for args in arg_lists[1:]] if self._pool else []
        return [fn(*arg_lists[0])] + [f.result() for f in futures]

    def recon(self, beta: float) -> tuple[float, float, np.ndarray]:
        """Mean squared error and mean KL of the sampler's batch; zeroes, then fills, the accumulators."""
        self._acc.zero_()
        for args in self._recon_args:
            args[19] = beta
        sse = sum(self._run(self._recon_fn, self._recon_args))
        return sse / self._batch, sum(self._kl[: self.threads]) / self._batch, self._z

    def curvature(self, gamma: float) -> float:
        """gamma * mean |c|^2 at the sampler's curvature points; adds to the accumulators."""
        for args in self._curv_args:
            args[10] = float(gamma) / self._m
        return float(sum(self._run(self._curv_fn, self._curv_args)))

    @torch.no_grad()
    def write_grads(self) -> None:
        """Set each parameter's .grad to the sum of the threads' accumulators.

        The .grad of every parameter but the two transposed ones is a view of the summed
        buffer, so this is one sum and two transposing copies.
        """
        torch.sum(self._acc, 0, out=self._total)
        for i, p in enumerate(self.params):
            g = self._total[self._offs[i]:self._offs[i + 1]].view(self._shapes[i])
            if i in (0, 4):
                if p.grad is None or p.grad.data_ptr() == g.data_ptr():
                    p.grad = torch.empty_like(p)
                p.grad.copy_(g.t())
            elif p.grad is None or p.grad.data_ptr() != g.data_ptr():
                p.grad = g

    @torch.no_grad()
    def refresh_weights(self) -> None:
        """Copy the updated first-layer weights into the kernels' transposed buffers."""
        self._enc0_t.copy_(self.params[0].t())
        self._dec0_t.copy_(self.params[4].t())
