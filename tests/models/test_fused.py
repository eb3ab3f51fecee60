"""The fused training kernels compute the same losses and gradients as autograd (float64 reference)."""

import numpy as np
import pytest
import torch

from curvvae.models.fused import FusedVAEStep
from curvvae.models.vae import VAE, VAEConfig, curvature_penalty, kl_term, reconstruction_loss
from curvvae.train import BatchSampler

pytestmark = pytest.mark.skipif(not FusedVAEStep.available(), reason="no C compiler for the fused kernels")


def _setup(time_input: bool, batch: int = 33, samples: int = 40, seed: int = 0):
    torch.manual_seed(seed)
    cfg = VAEConfig(data_dim=7, latent_dim=3, hidden=(64,), time_input=time_input)
    m32 = VAE(cfg)
    m64 = VAE(cfg).double()
    m64.load_state_dict(m32.state_dict())
    rng = np.random.default_rng(seed)
    if time_input:
        data, times = rng.normal(size=(5, 16, 7)), np.linspace(0, 1, 16)
    else:
        data, times = rng.normal(size=(80, 7)), None
    sampler = BatchSampler(data, times, batch, 3, samples, seed)
    sampler.sample_batch()
    return m32, m64, sampler


def _grads(model):
    return [p.grad.detach().double().clone() if p.grad is not None else torch.zeros_like(p, dtype=torch.float64)
            for p in model.parameters()]


def _assert_close(got, want, rtol):
    for g, w in zip(got, want):
        scale = max(w.abs().max().item(), 1e-6)
        assert (g - w).abs().max().item() <= rtol * scale + 1e-7, (g - w).abs().max().item() / scale


def _f64(a):
    return torch.from_numpy(np.asarray(a, dtype=np.float64))


@pytest.mark.parametrize("time_input", [True, False])
@pytest.mark.parametrize("threads", [1, 2])
def test_recon_and_kl_match_autograd(time_input, threads):
    m32, m64, s = _setup(time_input)
    beta = 0.3
    xin = _f64(s.xin)
    x_a, t_a = (xin, None) if not time_input else (xin[:, :-1], xin[:, -1])
    t_b = _f64(s.tb[:, 0]) if time_input else None
    mu, lv = m64.encode(x_a, t_a)
    z = mu + (0.5 * lv).exp() * _f64(s.eps)
    recon = reconstruction_loss(m64.decode(z, t_b), _f64(s.xb))
    kl = kl_term(mu, lv)
    (recon + beta * kl).backward()

    step = FusedVAEStep(m32, s, threads=threads)
    sse, kl_f, z_f = step.recon(beta)
    step.write_grads()
    step.close()
    assert sse == pytest.approx(recon.item(), rel=1e-5)
    assert kl_f == pytest.approx(kl.item(), rel=1e-5)
    assert np.allclose(z_f, z.detach().numpy(), atol=1e-5)
    _assert_close(_grads(m32), _grads(m64), 1e-4)


@pytest.mark.parametrize("time_input", [True, False])
def test_curvature_matches_autograd(time_input):
    m32, m64, s = _setup(time_input, seed=3)
    gamma = 0.7
    step = FusedVAEStep(m32, s, threads=2)
    _, _, z = step.recon(0.0)
    s.sample_curvature(z, 2e-3, (1.0, 2.0), 1e-8)
    pts = _f64(s.points)
    curv = curvature_penalty(m64.decode, pts[:, :3], _f64(s.steps), pts[:, 3:] if time_input else None)
    (gamma * curv).backward()

    step._acc.zero_()  # keep only the curvature's gradients
    value = step.curvature(gamma)
    step.write_grads()
    step.close()
    assert value == pytest.approx(gamma * curv.item(), rel=1e-3)
    got, want = _grads(m32), _grads(m64)
    _assert_close(got[4:], want[4:], 2e-3)  # decoder
    for g in got[:4]:  # the curvature term never reaches the encoder
        assert g.abs().max().item() == 0.0


def test_thread_count_does_not_change_the_result_beyond_rounding():
    results = []
    for threads in (1, 2):
        m32, _, s = _setup(True, batch=64, samples=64, seed=5)
        step = FusedVAEStep(m32, s, threads=threads)
        sse, _, z = step.recon(1e-3)
        s.sample_curvature(z, 1e-3, (1.0, 2.0), 1e-8)
        curv = step.curvature(1e-3)
        step.write_grads()
        step.close()
        results.append((sse, curv, _grads(m32)))
    assert results[0][0] == pytest.approx(results[1][0], rel=1e-6)
    assert results[0][1] == pytest.approx(results[1][1], rel=1e-4)
    _assert_close(results[0][2], results[1][2], 1e-4)
