"""The fused training kernels compute the same losses and gradients as autograd (float64 reference)."""

import pytest
import torch

from curvvae.models.fused import FusedVAEStep
from curvvae.models.vae import (VAE, VAEConfig, curvature_penalty, kl_term, reconstruction_loss,
                                sphere_steps)

pytestmark = pytest.mark.skipif(not FusedVAEStep.available(), reason="no C compiler for the fused kernels")


def _models(time_input: bool, seed: int = 0):
    torch.manual_seed(seed)
    cfg = VAEConfig(data_dim=7, latent_dim=3, hidden=(64,), time_input=time_input)
    m32 = VAE(cfg)
    m64 = VAE(cfg).double()
    m64.load_state_dict(m32.state_dict())
    return m32, m64


def _grads(model):
    return [p.grad.detach().double().clone() if p.grad is not None else torch.zeros_like(p, dtype=torch.float64)
            for p in model.parameters()]


def _assert_close(got, want, rtol):
    for g, w in zip(got, want):
        scale = max(w.abs().max().item(), 1e-6)
        assert (g - w).abs().max().item() <= rtol * scale + 1e-7, (g - w).abs().max().item() / scale


@pytest.mark.parametrize("time_input", [True, False])
@pytest.mark.parametrize("threads", [1, 2])
def test_recon_and_kl_match_autograd(time_input, threads):
    m32, m64 = _models(time_input)
    gen = torch.Generator().manual_seed(1)
    B = 33
    x_a, x_b = torch.randn(B, 7, generator=gen), torch.randn(B, 7, generator=gen)
    t_a, t_b = (torch.rand(B, generator=gen), torch.rand(B, generator=gen)) if time_input else (None, None)
    eps = torch.randn(B, 3, generator=gen)
    beta = 0.3

    mu, lv = m64.encode(x_a.double(), None if t_a is None else t_a.double())
    z = mu + (0.5 * lv).exp() * eps.double()
    recon = reconstruction_loss(m64.decode(z, None if t_b is None else t_b.double()), x_b.double())
    kl = kl_term(mu, lv)
    (recon + beta * kl).backward()

    step = FusedVAEStep(m32, threads=threads)
    step.zero_grads()
    sse, kl_f, z_f = step.recon(x_a, t_a, x_b, t_b, eps, beta)
    step.write_grads()
    step.close()
    assert sse == pytest.approx(recon.item(), rel=1e-5)
    assert kl_f == pytest.approx(kl.item(), rel=1e-5)
    assert torch.allclose(z_f.double(), z.detach(), atol=1e-5)
    _assert_close(_grads(m32), _grads(m64), 1e-4)


@pytest.mark.parametrize("time_input", [True, False])
def test_curvature_matches_autograd(time_input):
    m32, m64 = _models(time_input, seed=3)
    gen = torch.Generator().manual_seed(2)
    M = 40
    pts = torch.randn(M, 3 + int(time_input), generator=gen)
    h = sphere_steps(M, 3, 2e-3, gen)
    gamma = 0.7
    t64 = pts[:, 3:].double() if time_input else None
    curv = curvature_penalty(m64.decode, pts[:, :3].double(), h.double(), t64)
    (gamma * curv).backward()

    step = FusedVAEStep(m32, threads=2)
    step.zero_grads()
    value = step.curvature(pts, h, gamma, 1e-10)
    step.write_grads()
    step.close()
    assert value == pytest.approx(gamma * curv.item(), rel=1e-3)
    got, want = _grads(m32), _grads(m64)
    _assert_close(got[4:], want[4:], 2e-3)  # decoder
    for g in got[:4]:  # the curvature term never reaches the encoder
        assert g.abs().max().item() == 0.0
