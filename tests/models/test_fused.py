"""The fused C trainer computes the same losses, gradients and Adam steps as autograd and torch."""

import numpy as np
import pytest
import torch

from curvvae.models import fused
from curvvae.models.vae import VAE, VAEConfig, curvature_penalty, kl_term, reconstruction_loss
from curvvae.sampling import BatchSampler

pytestmark = pytest.mark.skipif(not fused.available(), reason="no C compiler for the fused kernels")


def _setup(time_input: bool, batch: int = 33, samples: int = 40, seed: int = 0, threads: int = 2, gamma=0.7,
           beta=0.3, lr=1e-3):
    torch.manual_seed(seed)
    cfg = VAEConfig(data_dim=7, latent_dim=3, hidden=(64,), time_input=time_input, beta=beta, gamma=gamma,
                    curv_samples=samples)
    m32 = VAE(cfg)
    m64 = VAE(cfg).double()
    m64.load_state_dict(m32.state_dict())
    rng = np.random.default_rng(seed)
    data, times = (rng.normal(size=(5, 16, 7)), np.linspace(0, 1, 16)) if time_input else (rng.normal(size=(80, 7)), None)
    sampler = fused.CSampler(data, times, batch, 3, samples, seed)
    trainer = fused.FusedTrainer(m32, sampler, lr=lr, threads=threads)
    return m32, m64, sampler, trainer


def _f64(a, dtype=np.float64):
    return torch.from_numpy(np.asarray(a, dtype=dtype))


def _autograd_terms(model, s, time_input, dtype=np.float64):
    xin = _f64(s.xin, dtype)
    x_a, t_a = (xin[:, :-1], xin[:, -1]) if time_input else (xin, None)
    mu, lv = model.encode(x_a, t_a)
    z = mu + (0.5 * lv).exp() * _f64(s.eps, dtype)
    recon = reconstruction_loss(model.decode(z, _f64(s.tb[:, 0], dtype) if time_input else None), _f64(s.xb, dtype))
    return recon, kl_term(mu, lv), z


def _assert_close(got, want, rtol):
    for g, w in zip(got, want):
        scale = max(w.abs().max().item(), 1e-6)
        assert (g.double() - w).abs().max().item() <= rtol * scale + 1e-7, (g.double() - w).abs().max().item() / scale


@pytest.mark.parametrize("time_input", [True, False])
@pytest.mark.parametrize("threads", [1, 2, 3])
def test_recon_and_kl_and_their_gradients_match_autograd(time_input, threads):
    m32, m64, s, tr = _setup(time_input, threads=threads)
    s.sample_batch()
    recon, kl, z = _autograd_terms(m64, s, time_input)
    (recon + 0.3 * kl).backward()
    sse, kl_f, z_f = tr.recon()
    assert sse == pytest.approx(recon.item(), rel=1e-5)
    assert kl_f == pytest.approx(kl.item(), rel=1e-5)
    assert np.allclose(z_f, z.detach().numpy(), atol=1e-5)
    _assert_close(tr.gradients(), [p.grad for p in m64.parameters()], 1e-4)
    tr.close()


@pytest.mark.parametrize("time_input", [True, False])
def test_curvature_and_its_gradients_match_autograd(time_input):
    m32, m64, s, tr = _setup(time_input, seed=3)
    s.sample_batch()
    _, _, z = tr.recon()
    tr.gradients()  # drop the reconstruction's gradients
    s.sample_curvature(z, 2e-3, (1.0, 2.0), 1e-8)
    pts = _f64(s.points)
    curv = curvature_penalty(m64.decode, pts[:, :3], _f64(s.steps), pts[:, 3:] if time_input else None)
    (0.7 * curv).backward()
    value = tr.curvature()
    got, want = tr.gradients(), [p.grad if p.grad is not None else torch.zeros_like(p) for p in m64.parameters()]
    tr.close()
    assert value == pytest.approx(0.7 * curv.item(), rel=1e-3)
    _assert_close(got[4:], want[4:], 2e-3)  # decoder
    for g in got[:4]:  # the curvature term never reaches the encoder
        assert g.abs().max().item() == 0.0


def test_the_step_takes_torch_adams_step():
    m32, _, s, tr = _setup(True, gamma=0.0, lr=1e-2)
    ref = VAE(m32.config)
    ref.load_state_dict(m32.state_dict())
    opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
    for _ in range(3):
        recon_f, kl_f, _ = tr.step()  # samples into s's buffers, then updates its own weights
        opt.zero_grad()
        recon, kl, _ = _autograd_terms(ref, s, True, np.float32)  # same batch
        (recon + 0.3 * kl).backward()
        opt.step()
        assert recon_f == pytest.approx(recon.item(), rel=1e-5)
    tr.export()
    tr.close()
    for (name, p), q in zip(m32.state_dict().items(), ref.state_dict().values()):
        assert (p - q).abs().max().item() < 1e-5, name


def test_thread_count_changes_the_result_only_by_rounding():
    results = []
    for threads in (1, 2):
        m32, _, s, tr = _setup(True, batch=64, samples=64, seed=5, threads=threads, lr=1e-3)
        out = tr.step()
        tr.export()
        tr.close()
        results.append((out, torch.cat([p.detach().flatten() for p in m32.parameters()])))
    assert results[0][0] == pytest.approx(results[1][0], rel=1e-5)
    # Adam's first step moves every weight by about +-lr, so a gradient whose sign is decided by
    # rounding may flip; all others agree to rounding.
    diff = (results[0][1] - results[1][1]).abs()
    assert (diff < 1e-6).float().mean().item() > 0.999 and diff.max().item() <= 2.1e-3


@pytest.mark.parametrize("time_input", [True, False])
def test_the_c_sampler_draws_what_the_numpy_sampler_draws(time_input):
    rng = np.random.default_rng(0)
    data, times = (rng.normal(size=(6, 16, 7)), np.linspace(0, 1, 16)) if time_input else (rng.normal(size=(90, 7)), None)
    c, py = fused.CSampler(data, times, 4000, 3, 4000, 1), BatchSampler(data, times, 4000, 3, 4000, 1)
    table = c.table
    for s in (c, py):
        s.sample_batch()
        # every encoder input is a row of the table; targets come from the same demonstration
        rows = {tuple(r) for r in table.round(6)}
        assert all(tuple(r) in rows for r in s.xin.round(6)[:200])
        assert abs(s.eps.mean()) < 0.05 and abs(s.eps.std() - 1) < 0.05
        z = np.random.default_rng(2).normal([1.0, -2.0, 0.5], [0.5, 1.0, 2.0], size=(4000, 3)).astype(np.float32)
        s.sample_curvature(z, 1e-3, (1.0, 2.0), 1e-8)
        assert np.allclose(s.points[:, :3].mean(0), z.mean(0), atol=0.1)
        assert np.allclose(s.points[:, :3].std(0), z.std(0), rtol=0.05)
        lengths = np.linalg.norm(s.steps, axis=1)
        assert np.allclose(lengths, lengths[0], rtol=1e-5) and 1e-3 <= lengths[0] <= 2e-3
    if time_input:  # decode targets come from the encoded sample's own demonstration
        T = 16
        src = {tuple(r): i // T for i, r in enumerate(table[:, :7].round(6))}
        a = [src[tuple(r)] for r in c.xin[:, :7].round(6)]
        b = [src[tuple(r)] for r in c.xb.round(6)]
        assert a == b
    c.close()
