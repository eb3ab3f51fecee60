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

    Usage per batch: zero_grads(); recon(...) -> (sse_mean, kl_mean, z_noisy);
    curvature(...) -> gamma * penalty; write_grads() adds everything to .grad.
    """

    def __init__(self, model, threads: int | None = None):
        if not self.supports(model):
            raise ValueError("the fused step needs encoder and decoder of the form Linear -> ReLU -> Linear "
                             f"with at most {MAX_DIM} inputs/outputs")
        lib = _load()
        if lib is None:
            raise RuntimeError(f"fused kernels unavailable: {_lib_error}")
        self._lib = lib
        c = model.config
        self.enc0, self.enc1 = model.encoder[0], model.encoder[2]
        self.dec0, self.dec1 = model.decoder[0], model.decoder[2]
        self.params = [self.enc0.weight, self.enc0.bias, self.enc1.weight, self.enc1.bias,
                       self.dec0.weight, self.dec0.bias, self.dec1.weight, self.dec1.bias]
        self.n_lat, self.n_t, self.hidden = c.latent_dim, c.time_dim, c.hidden[0]
        self.n_ein = self.enc0.in_features
        self.out_dim = self.dec1.out_features
        self.threads = max(1, threads or len(os.sched_getaffinity(0)))
        self._pool = ThreadPoolExecutor(self.threads - 1) if self.threads > 1 else None
        # One flat gradient buffer per thread, viewed per parameter; first-layer weights are
        # kept transposed (inputs x hidden) because the kernels stream over the hidden units.
        shapes = [tuple(reversed(p.shape)) if i in (0, 4) else tuple(p.shape) for i, p in enumerate(self.params)]
        sizes = [int(torch.Size(s).numel()) for s in shapes]
        self._acc = torch.zeros(self.threads, sum(sizes), dtype=torch.float32)
        offs = [0]
        for s in sizes:
            offs.append(offs[-1] + s)
        self._views = [[self._acc[t, offs[i]:offs[i + 1]].view(shapes[i]) for i in range(len(shapes))]
                       for t in range(self.threads)]
        self._scratch = torch.zeros(self.threads, 4, self.hidden, dtype=torch.float32)
        self._kl = (ctypes.c_double * self.threads)()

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

    def _map(self, fn, rows: int) -> list:
        bounds = [rows * i // self.threads for i in range(self.threads + 1)]
        spans = [(i, bounds[i], bounds[i + 1]) for i in range(self.threads)]
        if self._pool is None:
            return [fn(*spans[0])]
        # The calling thread takes the first span itself: one thread wake-up fewer per call.
        futures = [self._pool.submit(fn, *s) for s in spans[1:]]
        first = fn(*spans[0])
        return [first] + [f.result() for f in futures]

    def zero_grads(self) -> None:
        self._acc.zero_()

    @torch.no_grad()
    def recon(self, x_a, t_a, x_b, t_b, eps, beta: float):
        """Mean squared error and mean KL of the batch; returns (sse_mean, kl_mean, z_noisy)."""
        B = x_a.shape[0]
        xin = (x_a if t_a is None else torch.cat([x_a, t_a[:, None]], 1)).to(torch.float32).contiguous()
        tb = (torch.zeros(B, 0) if t_b is None else t_b[:, None]).to(torch.float32).contiguous()
        xb = x_b.to(torch.float32).contiguous()
        eps = eps.to(torch.float32).contiguous()
        z = torch.empty(B, self.n_lat, dtype=torch.float32)
        w = [self.enc0.weight.detach().t().contiguous(), self.enc0.bias.detach(), self.enc1.weight.detach(),
             self.enc1.bias.detach(), self.dec0.weight.detach().t().contiguous(), self.dec0.bias.detach(),
             self.dec1.weight.detach(), self.dec1.bias.detach()]
        w = [t.contiguous() for t in w]
        kl = self._kl

        def run(i, lo, hi):
            if hi <= lo:
                kl[i] = 0.0
                return 0.0
            g = self._views[i]
            return self._lib.recon_fused(
                hi - lo, B, self.n_ein, self.n_lat, self.n_t, self.hidden, self.out_dim,
                *[t.data_ptr() for t in w],
                xin[lo].data_ptr(), tb[lo].data_ptr() if self.n_t else tb.data_ptr(), xb[lo].data_ptr(),
                eps[lo].data_ptr(), float(beta), z[lo].data_ptr(),
                *[t.data_ptr() for t in g], self._scratch[i].data_ptr(),
                ctypes.byref(kl, i * ctypes.sizeof(ctypes.c_double)))

        sse = sum(self._map(run, B))
        return sse / B, sum(kl[: self.threads]) / B, z

    @torch.no_grad()
    def curvature(self, points, steps, gamma: float, div_eps: float) -> float:
        """gamma * mean_m |c_m|^2 at points (M, L[+1]) with steps h (M, L)."""
        pts = points.detach().to(torch.float32).contiguous()
        h = steps.detach().to(torch.float32).contiguous()
        rows = pts.shape[0]
        if pts.shape[1] != self.n_lat + self.n_t or h.shape != (rows, self.n_lat):
            raise ValueError(f"points {tuple(pts.shape)} / steps {tuple(h.shape)} do not fit "
                             f"{self.n_lat} latents + {self.n_t} time inputs")
        w1t = self.dec0.weight.detach().t().contiguous()
        b1 = self.dec0.bias.detach().contiguous()
        w2 = self.dec1.weight.detach().contiguous()
        coef = float(gamma) / rows

        def run(i, lo, hi):
            if hi <= lo:
                return 0.0
            g = self._views[i]
            return self._lib.curv_fused(hi - lo, self.n_lat + self.n_t, self.n_lat, self.hidden, self.out_dim,
                                        w1t.data_ptr(), b1.data_ptr(), w2.data_ptr(), pts[lo].data_ptr(),
                                        h[lo].data_ptr(), coef, float(div_eps),
                                        g[4].data_ptr(), g[5].data_ptr(), g[6].data_ptr(),
                                        self._scratch[i].data_ptr())

        return float(sum(self._map(run, rows)))

    @torch.no_grad()
    def write_grads(self) -> None:
        """Set each parameter's .grad to the sum of the threads' accumulators."""
        total = self._acc.sum(0) if self.threads > 1 else self._acc[0]
        views = self._views[0] if self.threads == 1 else None
        offs = 0
        for i, p in enumerate(self.params):
            n = p.numel()
            g = (views[i] if views is not None else total[offs:offs + n].view(self._views[0][i].shape))
            offs += n
            g = g.t() if i in (0, 4) else g
            if p.grad is None:
                p.grad = g.contiguous().clone()
            else:
                p.grad.copy_(g)
