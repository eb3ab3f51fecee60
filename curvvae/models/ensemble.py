"""K pose-model VAEs trained at once as one vectorised ensemble: stacked weights, one graph, one step.

What a sweep uses on a GPU, where one small model leaves the device idle: every op of the
training step runs on all K members together (batched matmuls over a leading model axis), so a
step costs about as many kernel launches as one model's. Members may differ in beta, gamma,
learning rate, seed and finite-difference step (tensors over the model axis); they share the
architecture (one hidden ReLU layer, `VAE`'s layout), the batch size and the curvature-sample
count.

The losses are `curvvae.models.vae`'s own functions (they reduce over the last axes, so each
member gets its own value), and the total is the sum over members: member k's parameters then
receive exactly the gradient of member k's loss. Each member is initialised as `train_vae` would
(torch.manual_seed(seed), then VAE(config)); the random draws (batches, noise, curvature points)
are the ensemble's own stream, on the device.

  VAEEnsemble     the stacked weights; encode/decode over (K, B, .) tensors; export to VAEs
  BatchedAdam     torch.optim.Adam's update with one learning rate per member
  EnsembleSampler every member's draws for a step
  train_ensemble  the loop: K (VAEConfig, TrainConfig) pairs in, K TrainResults (or errors) out

Pose setting only (no time input). Inside the loop nothing waits for the device except once per
log window, when the loss terms are read and diverged members are found; a member that diverges
is reported as failed and never disturbs the others (their gradients do not depend on it).
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
from torch import nn

from curvvae.models.vae import VAE, VAEConfig, curvature_penalty, kl_term, reconstruction_loss
from curvvae.train import TrainConfig, TrainResult

# Parameter names, in the order VAE.parameters() yields the matching tensors.
PARAMS = ("enc_w1", "enc_b1", "enc_w2", "enc_b2", "dec_w1", "dec_b1", "dec_w2", "dec_b2")


def _linears(model: VAE) -> tuple[nn.Linear, ...]:
    return model.encoder[0], model.encoder[2], model.decoder[0], model.decoder[2]


def check_members(configs: list[VAEConfig]) -> None:
    """Raise ValueError unless these configs can share one ensemble."""
    if not configs:
        raise ValueError("an ensemble needs at least one member")
    c0 = configs[0]
    if c0.time_input:
        raise ValueError("the ensemble trains pose models (time_input=False) only")
    if len(c0.hidden) != 1:
        raise ValueError(f"the ensemble needs one hidden layer, got hidden={c0.hidden}")
    shared = ("data_dim", "latent_dim", "hidden", "time_input", "curv_samples", "curv_div_eps", "cov_jitter")
    for i, c in enumerate(configs[1:], 1):
        for name in shared:
            if getattr(c, name) != getattr(c0, name):
                raise ValueError(f"ensemble member {i} has {name}={getattr(c, name)!r}, member 0 has "
                                 f"{getattr(c0, name)!r}: members must share {', '.join(shared)}")


class VAEEnsemble(nn.Module):
    """The weights of K one-hidden-layer VAEs, stacked; inputs and outputs carry a leading model axis.

    Layout (first axis: member): w1 (K, in, H), b1 (K, 1, H), w2 (K, H, out), b2 (K, 1, out), i.e.
    each nn.Linear's weight transposed, so a layer is one torch.baddbmm.
    """

    def __init__(self, models: list[VAE], device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32):
        super().__init__()
        check_members([m.config for m in models])
        self.config = models[0].config
        self.k = len(models)
        for i, name in enumerate(PARAMS):
            layer = i // 2
            if name.endswith("w1") or name.endswith("w2"):
                stacked = torch.stack([_linears(m)[layer].weight.detach().T for m in models])  # (K, in, out)
            else:
                stacked = torch.stack([_linears(m)[layer].bias.detach()[None, :] for m in models])  # (K, 1, out)
            self.register_parameter(name, nn.Parameter(stacked.to(device=device, dtype=dtype).contiguous()))

    @staticmethod
    def _mlp(x: torch.Tensor, w1, b1, w2, b2) -> torch.Tensor:
        hidden = torch.relu(torch.baddbmm(b1, x, w1))  # (K, B, H)
        return torch.baddbmm(b2, hidden, w2)  # (K, B, out)

    def encode(self, x: torch.Tensor, t: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """x (K, B, D) -> mu, logvar (K, B, L)."""
        out = self._mlp(x, self.enc_w1, self.enc_b1, self.enc_w2, self.enc_b2)  # (K, B, 2L)
        L = self.config.latent_dim
        return out[..., :L], out[..., L:]

    def decode(self, z: torch.Tensor, t: torch.Tensor | None = None) -> torch.Tensor:
        """z (K, B, L) -> (K, B, D). t is accepted (and ignored) for curvature_penalty's signature."""
        return self._mlp(z, self.dec_w1, self.dec_b1, self.dec_w2, self.dec_b2)

    @torch.no_grad()
    def export(self, models: list[VAE]) -> None:
        """Write each member's weights back into its VAE (in that VAE's dtype and device)."""
        for k, model in enumerate(models):
            for i, name in enumerate(PARAMS):
                layer = _linears(model)[i // 2]
                value = getattr(self, name)[k]
                target = layer.weight if name.endswith(("w1", "w2")) else layer.bias
                src = value.T if name.endswith(("w1", "w2")) else value[0]
                target.copy_(src.to(device=target.device, dtype=target.dtype))


class BatchedAdam:
    """torch.optim.Adam's update, in its order of operations, with a learning rate per member.

    lr: (K,) tensor; every parameter's first axis is the member axis.
    """

    def __init__(self, params: list[nn.Parameter], lr: torch.Tensor, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params = list(params)
        self.lr = lr.to(self.params[0])
        self.betas, self.eps = betas, eps
        self.steps = 0
        self.m1 = [torch.zeros_like(p) for p in self.params]
        self.m2 = [torch.zeros_like(p) for p in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        b1, b2 = self.betas
        self.steps += 1
        bias1 = 1.0 - b1 ** self.steps
        bias2_sqrt = math.sqrt(1.0 - b2 ** self.steps)
        for p, m1, m2 in zip(self.params, self.m1, self.m2):
            g = p.grad
            m1.lerp_(g, 1.0 - b1)
            m2.mul_(b2).addcmul_(g, g, value=1.0 - b2)
            denom = (m2.sqrt() / bias2_sqrt).add_(self.eps)
            step_size = (self.lr / bias1).reshape(-1, *([1] * (p.dim() - 1)))
            p.sub_(step_size * (m1 / denom))


class EnsembleSampler:
    """Every member's random draws for one step, on the device, from one seeded generator.

    Per batch: K independent batches of poses drawn with replacement and the reparameterisation
    noise; per curvature estimate: points from a Gaussian fitted to each member's noisy
    embeddings and steps of length step_k * U(lo_k, hi_k) uniform on the sphere, as the
    single-model samplers (curvvae.sampling) draw them.
    """

    def __init__(self, data: torch.Tensor, k: int, batch: int, latent_dim: int, curv_samples: int, seed: int):
        if data.ndim != 2 or data.shape[0] < 1:
            raise ValueError(f"pose data must be (P, D) with P >= 1, got {tuple(data.shape)}")
        if batch < 2:
            raise ValueError(f"batch must be >= 2, got {batch}")
        self.data, self.k, self.batch, self.latent_dim, self.m = data, k, batch, latent_dim, curv_samples
        self.gen = torch.Generator(device=data.device)
        self.gen.manual_seed(int(seed) & (2**63 - 1))

    def sample_batch(self) -> tuple[torch.Tensor, torch.Tensor]:
        """x (K, B, D) and eps (K, B, L)."""
        idx = torch.randint(self.data.shape[0], (self.k, self.batch), generator=self.gen, device=self.data.device)
        eps = torch.randn((self.k, self.batch, self.latent_dim), generator=self.gen, device=self.data.device,
                          dtype=self.data.dtype)
        return self.data[idx], eps

    def sample_curvature(self, z_noisy: torch.Tensor, step: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                         cov_jitter: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """points (K, M, L), steps (K, M, L), ok (K,): False where a member's covariance is degenerate.

        A degenerate member gets unit-covariance points (so the step still runs) and is reported.
        """
        z = z_noisy.detach()
        K, B, L = z.shape
        mean = z.mean(dim=1, keepdim=True)  # (K, 1, L)
        centred = z - mean
        eye = torch.eye(L, device=z.device, dtype=z.dtype)
        cov = centred.transpose(1, 2) @ centred / max(B - 1, 1) + cov_jitter * eye  # (K, L, L)
        chol, info = torch.linalg.cholesky_ex(cov)
        ok = (info == 0) & torch.isfinite(cov).flatten(1).all(dim=1)
        chol = torch.where(ok[:, None, None], chol, eye)
        normals = torch.randn((K, self.m, L), generator=self.gen, device=z.device, dtype=z.dtype)
        points = mean + normals @ chol.transpose(1, 2)  # (K, M, L)
        u = torch.rand((K, 1, 1), generator=self.gen, device=z.device, dtype=z.dtype)
        radius = step.reshape(K, 1, 1) * (lo.reshape(K, 1, 1) + (hi - lo).reshape(K, 1, 1) * u)
        dirs = torch.randn((K, self.m, L), generator=self.gen, device=z.device, dtype=z.dtype)
        norm = dirs.norm(dim=-1, keepdim=True)
        # an exact zero has no direction (probability ~0 in float32 normals): any other unit vector will do
        dirs = torch.where(norm > 0, dirs / norm.clamp_min(torch.finfo(z.dtype).tiny), eye[0])
        return points, dirs * radius, ok


def _member_tensor(values, like: torch.Tensor) -> torch.Tensor:
    return torch.tensor(values, dtype=like.dtype, device=like.device)


def member_hyper(configs: list[VAEConfig], like: torch.Tensor) -> dict:
    """The members' loss weights and curvature-step settings as (K,) tensors of like's dtype and device."""
    return {
        "beta": _member_tensor([c.beta for c in configs], like),
        "gamma": _member_tensor([c.gamma for c in configs], like),
        "curv_step": _member_tensor([c.curv_step for c in configs], like),
        "jitter_lo": _member_tensor([c.curv_step_jitter[0] for c in configs], like),
        "jitter_hi": _member_tensor([c.curv_step_jitter[1] for c in configs], like),
        "any_curvature": any(c.gamma > 0 for c in configs),
    }


def ensemble_terms(ens: VAEEnsemble, x: torch.Tensor, eps: torch.Tensor, sampler: EnsembleSampler | None,
                   hyper: dict[str, torch.Tensor], cov_jitter: float):
    """One step's loss terms per member (K,): total, recon, KL, curvature (0 where gamma = 0), ok.

    hyper: `member_hyper`. Also returns the curvature points and steps it drew (None when no member
    has gamma > 0).
    """
    mu, logvar = ens.encode(x)
    z = mu + (0.5 * logvar).exp() * eps
    recon = reconstruction_loss(ens.decode(z), x)  # (K,)
    kl = kl_term(mu, logvar)  # (K,)
    total = recon + hyper["beta"] * kl
    curv = torch.zeros_like(recon)
    ok = torch.ones_like(recon, dtype=torch.bool)
    points = steps = None
    gamma = hyper["gamma"]
    if hyper["any_curvature"]:
        points, steps, ok = sampler.sample_curvature(z, hyper["curv_step"], hyper["jitter_lo"], hyper["jitter_hi"],
                                                     cov_jitter)
        c = curvature_penalty(ens.decode, points, steps, None, ens.config.curv_div_eps)  # (K,)
        curv = torch.where(gamma > 0, c, torch.zeros_like(c))
        total = total + torch.where(gamma > 0, gamma * c, torch.zeros_like(c))
    return total, recon, kl, curv, ok, points, steps


def train_ensemble(members: list[tuple[VAEConfig, TrainConfig]], data: np.ndarray, device: str = "cpu",
                   seed: int | None = None, dtype: torch.dtype = torch.float32):
    """Train every (model config, train config) pair at once on the same pose data (P, D), normalised.

    Members must share the architecture (check_members), batches and batch_size. Returns one entry
    per member, in order: a `curvvae.train.TrainResult` (model on the CPU, fused=False), or the
    FloatingPointError that describes how it diverged.
    """
    configs = [mc for mc, _ in members]
    trains = [tc for _, tc in members]
    check_members(configs)
    batches, batch_size = trains[0].batches, trains[0].batch_size
    for i, tc in enumerate(trains):
        if (tc.batches, tc.batch_size) != (batches, batch_size):
            raise ValueError(f"ensemble member {i} trains {tc.batches} batches of {tc.batch_size}, member 0 "
                             f"{batches} of {batch_size}: members must share both")
    data = np.asarray(data)
    if data.ndim != 2 or data.shape[1] != configs[0].data_dim:
        raise ValueError(f"pose data must be (P, {configs[0].data_dim}), got {data.shape}")
    models = []
    for mc, tc in zip(configs, trains):
        torch.manual_seed(tc.seed)  # the same initial weights as train_vae gives this member
        models.append(VAE(mc))
    ens = VAEEnsemble(models, device=device, dtype=dtype)
    x_all = torch.as_tensor(data, dtype=dtype, device=device)
    c0 = configs[0]
    if seed is None:  # one stream per set of member seeds, so a rerun repeats itself
        seed = int(np.random.SeedSequence([tc.seed for tc in trains]).generate_state(1, np.uint64)[0])
    sampler = EnsembleSampler(x_all, len(models), batch_size, c0.latent_dim, c0.curv_samples, seed)
    like = ens.enc_b1
    hyper = member_hyper(configs, like)
    opt = BatchedAdam(list(ens.parameters()), _member_tensor([tc.lr for tc in trains], like))
    log_every = trains[0].log_every
    names = ("total", "recon", "kl", "curvature")
    curves = [{"batch": [], **{n: [] for n in names}} for _ in models]
    window = torch.zeros((4, len(models)), dtype=torch.float64, device=device)
    bad = torch.zeros(len(models), dtype=torch.bool, device=device)
    failed: dict[int, str] = {}
    n_window = 0
    t0 = time.perf_counter()
    for step in range(1, batches + 1):
        x, eps = sampler.sample_batch()
        total, recon, kl, curv, ok, _, _ = ensemble_terms(ens, x, eps, sampler, hyper, c0.cov_jitter)
        opt.zero_grad()
        total.sum().backward()  # member k's parameters get the gradient of member k's loss only
        opt.step()
        with torch.no_grad():
            window += torch.stack([total, recon, kl, curv]).double()
            bad |= ~ok
        n_window += 1
        if step % log_every == 0 or step == batches:
            avg = (window / n_window).cpu().numpy()  # the one wait for the device per window
            bad_now = bad.cpu().numpy()
            for k, curve in enumerate(curves):
                if k in failed:
                    continue
                if bad_now[k] or not np.all(np.isfinite(avg[:, k])):
                    why = ("the batch's noisy embeddings have a degenerate covariance" if bad_now[k] else
                           f"loss {avg[0, k]} (recon {avg[1, k]}, kl {avg[2, k]}, curvature {avg[3, k]})")
                    failed[k] = f"training diverged by batch {step}: {why}; try a lower lr"
                    continue
                curve["batch"].append(step)
                for j, name in enumerate(names):
                    curve[name].append(float(avg[j, k]))
            window.zero_()
            n_window = 0
    if device != "cpu" and torch.device(device).type == "cuda":
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    ens.export(models)
    results = []
    for k, (model, curve) in enumerate(zip(models, curves)):
        if k in failed:
            results.append(FloatingPointError(failed[k]))
            continue
        final = {n: curve[n][-1] for n in names}
        results.append(TrainResult(model=model.eval(), curve=curve, seconds=seconds / len(models), fused=False,
                                   final=final))
    return results
