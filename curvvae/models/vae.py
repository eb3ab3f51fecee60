"""CurvVAE and beta-VAE (gamma = 0): the model, its config and its losses.

One file for the model family, top-down: config -> network -> losses.

Two settings share this code:
  * trajectory model g(z, t): encoder f(x, t) -> (mu, log sigma^2), decoder
    g(z, t) -> pose, trained on pairs (encode (x_a, t_a), decode at t_b);
  * pose model g(z) (the paper's Fig. 4 setting): no time input.

The losses are written exactly as in the paper (section III) and the
authors' code (docs/paper.md); they are what the
autograd training step uses and the readable reference that the fused C
trainer (`curvvae.models.fused`) is tested against. Where the curvature is
measured (points and steps) is drawn by the samplers in `curvvae.train`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from curvvae.data.demos import FORK_POSE_NAMES
from curvvae.models import LATENT_DIM


@dataclass
class VAEConfig:
    """Architecture and loss weights. Defaults are the paper's trajectory model."""

    data_dim: int = len(FORK_POSE_NAMES)  # D: pose dimension (xyz + quaternion for the fork)
    latent_dim: int = LATENT_DIM  # paper: 3
    hidden: tuple[int, ...] = (1000,)  # hidden widths of encoder and decoder; paper: one layer of 1000 ReLUs
    time_input: bool = True  # True: g(z, t) trajectory model; False: pose model g(z)
    beta: float = 1e-3  # weight of the KL term
    gamma: float = 1e-3  # weight of the curvature term; 0 gives the beta-VAE
    curv_samples: int = 512  # latent points per curvature estimate (authors: 512)
    curv_step: float = 1e-3  # radius of the finite-difference sphere shell (authors' epsilon_scale)
    curv_step_jitter: tuple[float, float] = (1.0, 2.0)  # radius multiplied by U(lo, hi), fresh each batch
    curv_div_eps: float = 1e-10  # e in the denominators, avoids 0/0
    cov_jitter: float = 1e-8  # added to the fitted covariance's diagonal (authors' singularity removal)

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        self.curv_step_jitter = tuple(float(v) for v in self.curv_step_jitter)
        checks = [
            (self.data_dim >= 1, f"data_dim must be >= 1, got {self.data_dim}"),
            (self.latent_dim >= 1, f"latent_dim must be >= 1, got {self.latent_dim}"),
            (len(self.hidden) >= 1 and min(self.hidden) >= 1, f"hidden widths must be >= 1, got {self.hidden}"),
            (self.beta >= 0, f"beta must be >= 0, got {self.beta}"),
            (self.gamma >= 0, f"gamma must be >= 0, got {self.gamma}"),
            (self.curv_samples >= 2, f"curv_samples must be >= 2, got {self.curv_samples}"),
            (self.curv_step > 0, f"curv_step must be > 0, got {self.curv_step}"),
            (len(self.curv_step_jitter) == 2 and 0 < self.curv_step_jitter[0] <= self.curv_step_jitter[1],
             f"curv_step_jitter must be (lo, hi) with 0 < lo <= hi, got {self.curv_step_jitter}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)

    @property
    def family(self) -> str:
        return "curvvae" if self.gamma > 0 else "betavae"

    @property
    def time_dim(self) -> int:
        return 1 if self.time_input else 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d["curv_step_jitter"] = list(self.curv_step_jitter)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "VAEConfig":
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown VAE config field(s): {sorted(unknown)}")
        return cls(**d)


def _mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class VAE(nn.Module):
    """Encoder f(x[, t]) -> (mu, logvar); decoder g(z[, t]) -> x. Works in normalised units."""

    def __init__(self, config: VAEConfig):
        super().__init__()
        self.config = c = config
        # The two heads (mu, log sigma^2) share one output layer: rows [:L] are mu, [L:] logvar.
        self.encoder = _mlp([c.data_dim + c.time_dim, *c.hidden, 2 * c.latent_dim])
        self.decoder = _mlp([c.latent_dim + c.time_dim, *c.hidden, c.data_dim])

    def _with_time(self, v: torch.Tensor, t: torch.Tensor | None) -> torch.Tensor:
        if not self.config.time_input:
            return v
        if t is None:
            raise ValueError("this is a trajectory model g(z, t): a time input is required")
        return torch.cat([v, t.reshape(-1, 1).to(v.dtype)], dim=1)

    def encode(self, x: torch.Tensor, t: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.encoder(self._with_time(x, t))  # (B, 2L)
        L = self.config.latent_dim
        return out[:, :L], out[:, L:]

    def decode(self, z: torch.Tensor, t: torch.Tensor | None = None) -> torch.Tensor:
        return self.decoder(self._with_time(z, t))  # (B, D)

    @torch.no_grad()
    def decode_grid(self, z: torch.Tensor, t: torch.Tensor, rows_per_chunk: int = 4096) -> torch.Tensor:
        """Every latent at every time: z (K, L), t (n,) -> (K, n, D), for trajectory models.

        The first layer is affine in (z, t), so W [z, t] + b = (W_z z + b) + W_t t is computed
        as K + n rows and broadcast, instead of K * n; chunks keep the hidden activations in cache.
        """
        first, rest = self.decoder[0], self.decoder[1:]
        L = self.config.latent_dim
        a_z = torch.addmm(first.bias, z, first.weight[:, :L].T)  # (K, H)
        a_t = t[:, None] * first.weight[:, L].contiguous()  # (n, H)
        K, n = z.shape[0], t.shape[0]
        out = torch.empty(K, n, self.config.data_dim, dtype=a_z.dtype)
        step = max(1, rows_per_chunk // n)
        for lo in range(0, K, step):
            hidden = a_z[lo:lo + step, None, :] + a_t[None]  # (k, n, H)
            out[lo:lo + step] = rest(hidden)
        return out


# --- losses -----------------------------------------------------------------------------------


# Each loss reduces over its last axes only, so a leading model axis (K, ...) gives one value per
# model: the vectorised ensemble (curvvae.models.ensemble) trains with these same functions.


def reconstruction_loss(x_hat: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Mean over points of the squared error ||x - x_hat||^2 (summed over pose dimensions)."""
    return (x_hat - x).square().sum(dim=-1).mean(dim=-1)


def kl_term(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """Mean over points of KL(N(mu, sigma^2) || N(0, I)).

    = (||mu||^2 + sum_d (sigma_d^2 - log sigma_d^2) - d) / 2: the paper's term
    with the constant that makes it zero at the prior (the constant changes no
    gradient).
    """
    return 0.5 * (mu.square() + logvar.exp() - logvar - 1.0).sum(dim=-1).mean(dim=-1)


def curvature_penalty(decode, z: torch.Tensor, h: torch.Tensor, t: torch.Tensor | None = None,
                      div_eps: float = 1e-10) -> torch.Tensor:
    """Mean over samples of the squared finite-difference extrinsic curvature (paper eq. in III-B).

    c = (D+/(|D+|+e) - D-/(|D-|+e)) / (|D+|+e),  D+ = g(z+h) - g(z),  D- = g(z) - g(z-h).
    For a curve of radius R this is ~1/R^2, whatever the latent scaling. As in
    the authors' code the three inputs are constants (no gradient reaches the
    encoder) and the lengths are detached; t is held fixed across the three.
    """
    z = z.detach()
    h = h.detach()
    t = None if t is None else t.detach()
    g0, gp, gm = decode(z, t), decode(z + h, t), decode(z - h, t)
    d_plus, d_minus = gp - g0, g0 - gm
    n_plus = d_plus.norm(dim=-1, keepdim=True).detach() + div_eps
    n_minus = d_minus.norm(dim=-1, keepdim=True).detach() + div_eps
    c = (d_plus / n_plus - d_minus / n_minus) / n_plus
    return c.square().sum(dim=-1).mean(dim=-1)
