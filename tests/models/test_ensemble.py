"""The vectorised ensemble: each member's losses, gradients and Adam steps are those of its single model."""

import numpy as np
import pytest
import torch

from curvvae.models.ensemble import (PARAMS, BatchedAdam, EnsembleSampler, VAEEnsemble, check_members,
                                     ensemble_terms, member_hyper, train_ensemble)
from curvvae.models.vae import VAE, VAEConfig, curvature_penalty, kl_term, reconstruction_loss
from curvvae.train import TrainConfig

HIDDEN = (16,)


def _configs(betas, gammas, **kw):
    return [VAEConfig(data_dim=7, latent_dim=3, hidden=HIDDEN, time_input=False, beta=b, gamma=g,
                      curv_samples=24, curv_step=0.3, curv_step_jitter=(1.0, 2.0), **kw)
            for b, g in zip(betas, gammas)]


def _models(configs, seed=0, dtype=torch.float64):
    torch.manual_seed(seed)
    return [VAE(c).to(dtype) for c in configs]


def _member_grad(ens, name, k):
    g = getattr(ens, name).grad[k]
    return g.T if name.endswith(("w1", "w2")) else g[0]  # back to nn.Linear's layout


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_each_members_losses_and_gradients_are_its_single_models(seed):
    configs = _configs([1e-5, 3e-2, 1e-3, 0.5], [0.7, 0.0, 2e-3, 5.0])
    models = _models(configs, seed)
    ens = VAEEnsemble(models, dtype=torch.float64)
    data = torch.from_numpy(np.random.default_rng(seed).normal(size=(50, 7)))
    sampler = EnsembleSampler(data, len(models), 20, 3, 24, seed)
    x, eps = sampler.sample_batch()
    total, recon, kl, curv, ok, points, steps = ensemble_terms(ens, x, eps, sampler, member_hyper(configs, data), 1e-8)
    total.sum().backward()
    assert ok.all()
    for k, (cfg, model) in enumerate(zip(configs, models)):
        mu, logvar = model.encode(x[k])
        r = reconstruction_loss(model.decode(mu + (0.5 * logvar).exp() * eps[k]), x[k])
        d = kl_term(mu, logvar)
        c = curvature_penalty(model.decode, points[k], steps[k]) if cfg.gamma > 0 else torch.zeros(())
        loss = r + cfg.beta * d + cfg.gamma * c
        loss.backward()
        assert recon[k].item() == pytest.approx(r.item(), rel=1e-12)
        assert kl[k].item() == pytest.approx(d.item(), rel=1e-12)
        assert curv[k].item() == pytest.approx(c.item(), rel=1e-10)
        assert total[k].item() == pytest.approx(loss.item(), rel=1e-10)
        for name, p in zip(PARAMS, model.parameters()):
            want = p.grad
            got = _member_grad(ens, name, k)
            assert got.shape == want.shape
            assert torch.allclose(got, want, rtol=1e-9, atol=1e-12), (k, name, (got - want).abs().max().item())


def test_batched_adam_takes_torch_adams_step_with_each_members_learning_rate():
    configs = _configs([1e-3] * 3, [0.0] * 3)
    models = _models(configs, dtype=torch.float32)
    ens = VAEEnsemble(models)
    lrs = [1e-2, 1e-4, 3e-3]
    opt = BatchedAdam(list(ens.parameters()), torch.tensor(lrs))
    refs = [VAE(c) for c in configs]
    for ref, m in zip(refs, models):
        ref.load_state_dict(m.state_dict())
    ref_opts = [torch.optim.Adam(r.parameters(), lr=lr) for r, lr in zip(refs, lrs)]
    gen = torch.Generator().manual_seed(3)
    for _ in range(4):
        grads = [[torch.randn(p.shape, generator=gen) for p in r.parameters()] for r in refs]
        opt.zero_grad()
        for name in PARAMS:
            p = getattr(ens, name)
            p.grad = torch.zeros_like(p)
        for k, (r, ro) in enumerate(zip(refs, ref_opts)):
            for name, p, g in zip(PARAMS, r.parameters(), grads[k]):
                p.grad = g.clone()
                target = getattr(ens, name).grad
                target[k] = g.T if name.endswith(("w1", "w2")) else g[None]
            ro.step()
        opt.step()
    ens.export(models)
    for m, r in zip(models, refs):
        for (name, p), q in zip(m.state_dict().items(), r.state_dict().values()):
            assert torch.allclose(p, q, rtol=1e-5, atol=1e-7), name


def test_sampler_draws_each_members_batch_and_fits_each_members_gaussian():
    data = torch.arange(60 * 7, dtype=torch.float64).reshape(60, 7)
    s = EnsembleSampler(data, 2, 4000, 3, 4000, seed=5)
    x, eps = s.sample_batch()
    rows = {tuple(r) for r in data.tolist()}
    assert x.shape == (2, 4000, 7) and all(tuple(r) in rows for r in x[0, :300].tolist())
    assert not torch.equal(x[0], x[1])  # members draw their own batches
    assert abs(eps.mean().item()) < 0.05 and abs(eps.std().item() - 1) < 0.05
    rng = np.random.default_rng(2)
    z = torch.from_numpy(np.stack([rng.normal([1.0, -2.0, 0.5], [0.5, 1.0, 2.0], size=(4000, 3)),
                                   rng.normal([-3.0, 0.0, 4.0], [2.0, 0.1, 1.0], size=(4000, 3))]))
    step, lo, hi = torch.tensor([1e-3, 0.5]), torch.tensor([1.0, 1.0]), torch.tensor([2.0, 1.0])
    points, steps, ok = s.sample_curvature(z, step, lo, hi, 1e-8)
    assert ok.all()
    for k in range(2):
        assert torch.allclose(points[k].mean(0), z[k].mean(0), atol=0.1)
        assert torch.allclose(points[k].std(0), z[k].std(0), rtol=0.05)
        lengths = steps[k].norm(dim=1)
        assert torch.allclose(lengths, lengths[0].expand_as(lengths), rtol=1e-9)
        assert step[k] * lo[k] <= lengths[0] <= step[k] * hi[k]
    assert lengths[0].item() == pytest.approx(0.5)  # member 1: no jitter


def test_a_degenerate_member_is_flagged_and_the_others_are_not():
    s = EnsembleSampler(torch.zeros(10, 7), 2, 8, 3, 16, seed=0)
    z = torch.randn(2, 8, 3)
    z[1] = 1.0  # every embedding equal: zero covariance, and no jitter to rescue it
    _, _, ok = s.sample_curvature(z, torch.ones(2), torch.ones(2), torch.ones(2), 0.0)
    assert ok.tolist() == [True, False]


def test_export_round_trips_every_weight():
    configs = _configs([1e-3] * 2, [1e-3] * 2)
    models = _models(configs, dtype=torch.float32)
    copies = _models(configs, seed=99, dtype=torch.float32)
    VAEEnsemble(models).export(copies)
    for m, c in zip(models, copies):
        for p, q in zip(m.parameters(), c.parameters()):
            assert torch.equal(p, q)


def test_members_must_share_the_architecture():
    a, b = _configs([1e-3, 1e-3], [0.0, 0.0])
    b.hidden = (24,)
    with pytest.raises(ValueError, match="hidden"):
        check_members([a, b])
    traj = VAEConfig(hidden=HIDDEN)
    with pytest.raises(ValueError, match="pose models"):
        check_members([traj])


def _train(configs, lrs, batches=60, seed=11):
    members = [(c, TrainConfig(batches=batches, batch_size=32, lr=lr, seed=i, log_every=20))
               for i, (c, lr) in enumerate(zip(configs, lrs))]
    u = np.random.default_rng(0).uniform(-1, 1, size=(80, 2))  # points on a curved 2-D sheet in 7-D
    data = np.column_stack([u[:, 0], u[:, 1], u[:, 0] * u[:, 1], np.sin(2 * u[:, 0]), np.cos(u[:, 1]),
                            0.3 * u[:, 0] ** 2, 0.3 * u[:, 1]])
    return train_ensemble(members, data, seed=seed), data


def test_training_lowers_every_members_loss_and_returns_usable_models():
    configs = _configs([1e-5, 1e-3, 1e-5], [0.0, 0.0, 1e-3])
    results, data = _train(configs, [3e-3, 3e-3, 3e-3], batches=100)
    for r, c in zip(results, configs):
        assert r.curve["batch"] == [20, 40, 60, 80, 100]
        assert r.curve["recon"][-1] < 0.6 * r.curve["recon"][0]
        assert (r.final["curvature"] > 0) == (c.gamma > 0)
        with torch.no_grad():
            mu, _ = r.model.encode(torch.as_tensor(data, dtype=torch.float32))
            assert r.model.decode(mu).shape == (80, 7)


def test_a_member_trains_the_same_whoever_its_neighbours_are():
    a, b = _configs([1e-4, 1e-2], [1e-3, 0.5])
    c = _configs([0.3], [10.0])[0]
    first, _ = _train([a, b], [3e-3, 1e-3])
    second, _ = _train([a, c], [3e-3, 1e-4])
    for p, q in zip(first[0].model.parameters(), second[0].model.parameters()):
        assert torch.equal(p, q)
    assert first[0].curve == second[0].curve


def test_a_diverging_member_is_reported_and_the_others_finish():
    configs = _configs([1e-3, 1e-3], [0.0, 0.0])
    results, _ = _train(configs, [3e-3, 1e9], batches=40)
    assert not isinstance(results[0], Exception) and np.isfinite(results[0].final["total"])
    assert isinstance(results[1], FloatingPointError) and "diverged" in str(results[1])
