"""The CurvVAE losses against geometry and closed forms; config validation; the network's interface."""

import numpy as np
import pytest
import torch
from torch.distributions import Normal, kl_divergence

from curvvae.models.vae import VAE, VAEConfig, curvature_penalty, kl_term, reconstruction_loss


def sphere_steps(n: int, dim: int, radius: float, generator: torch.Generator | None = None,
                 dtype=torch.float32) -> torch.Tensor:
    """n steps of length `radius`, directions uniform on the sphere in R^dim (the h of the tests)."""
    while True:
        raw = torch.randn(n, dim, generator=generator, dtype=dtype)
        norm = raw.norm(dim=1, keepdim=True)
        if bool((norm > 0).all()):  # randn can return exact zeros: draw again, as the authors do
            return raw / norm * radius


SEEDS = [0, 1, 2]


def _random_embedding(rng, dim_in, dim_out):
    """An orthonormal map R^dim_in -> R^dim_out and an offset: curvature must not depend on them."""
    q, _ = np.linalg.qr(rng.normal(size=(dim_out, dim_out)))
    return torch.as_tensor(q[:, :dim_in], dtype=torch.float64), torch.as_tensor(rng.normal(size=dim_out))


def _circle_decoder(R, k, rng):
    """g(z) = circle of radius R, arc-length parametrised in k*z, embedded in R^5."""
    Q, off = _random_embedding(rng, 2, 5)

    def decode(z, t=None):
        a = k * z[:, 0] / R
        return torch.stack([R * torch.cos(a), R * torch.sin(a)], dim=1) @ Q.T + off
    return decode


def _sphere_decoder(R, k, rng):
    """Inverse gnomonic projection: every line in the 2-D latent maps onto a great circle of radius R."""
    Q, off = _random_embedding(rng, 3, 4)

    def decode(z, t=None):
        p = torch.cat([k * z, torch.ones(z.shape[0], 1, dtype=z.dtype)], dim=1)
        return R * p / p.norm(dim=1, keepdim=True) @ Q.T + off
    return decode


def _points(gen, n, dim):
    return torch.randn(n, dim, generator=gen, dtype=torch.float64)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("R", [0.5, 2.0, 10.0])
def test_curvature_of_a_circle_is_one_over_radius_squared(seed, R):
    rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    z = _points(gen, 256, 1)
    h = sphere_steps(256, 1, 1e-4, gen, dtype=torch.float64)
    c = curvature_penalty(_circle_decoder(R, 1.0, rng), z, h)
    assert c.dtype == torch.float64
    assert c.item() == pytest.approx(1.0 / R ** 2, rel=1e-4)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("k", [0.1, 1.0, 10.0])
def test_curvature_is_independent_of_the_latent_scaling(seed, k):
    rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    R = 2.0
    z = _points(gen, 256, 1)
    h = sphere_steps(256, 1, 1e-4, gen, dtype=torch.float64)
    c = curvature_penalty(_circle_decoder(R, k, rng), z, h)
    assert c.item() == pytest.approx(1.0 / R ** 2, rel=1e-3)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("R,k", [(0.5, 1.0), (2.0, 0.1), (10.0, 10.0)])
def test_curvature_of_a_sphere_is_one_over_radius_squared_in_every_direction(seed, R, k):
    rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    decode = _sphere_decoder(R, k, rng)
    z = 0.5 * _points(gen, 512, 2) / k  # within the region where the projection is well conditioned
    h = sphere_steps(512, 2, 1e-5 / k, gen, dtype=torch.float64)
    # per direction (one sample at a time), not only on average
    per_sample = torch.stack([curvature_penalty(decode, z[i:i + 1], h[i:i + 1]) for i in range(0, 512, 16)])
    assert per_sample.numpy() == pytest.approx(np.full(len(per_sample), 1.0 / R ** 2), rel=1e-2)
    assert curvature_penalty(decode, z, h).item() == pytest.approx(1.0 / R ** 2, rel=1e-3)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("latent_dim", [1, 3])
def test_curvature_of_an_affine_decoder_is_zero(seed, latent_dim):
    gen = torch.Generator().manual_seed(seed)
    A = torch.randn(6, latent_dim, generator=gen, dtype=torch.float64)
    b = torch.randn(6, generator=gen, dtype=torch.float64)
    z = _points(gen, 256, latent_dim)
    h = sphere_steps(256, latent_dim, 1e-3, gen, dtype=torch.float64)
    assert curvature_penalty(lambda z, t=None: z @ A.T + b, z, h).item() < 1e-12


def _tiny_decoder(time_input, seed=0):
    torch.manual_seed(seed)
    return VAE(VAEConfig(data_dim=4, latent_dim=2, hidden=(16,), time_input=time_input)).double()


def test_curvature_term_gives_no_gradient_to_its_inputs():
    model = _tiny_decoder(time_input=True)
    gen = torch.Generator().manual_seed(3)
    z = _points(gen, 64, 2).requires_grad_()
    h = sphere_steps(64, 2, 1e-2, gen, dtype=torch.float64).requires_grad_()
    t = torch.rand(64, generator=gen, dtype=torch.float64).requires_grad_()
    curvature_penalty(model.decode, z, h, t).backward()
    assert z.grad is None and h.grad is None and t.grad is None
    assert all(p.grad is not None for p in model.decoder.parameters())  # the decoder still learns from it


def test_curvature_holds_time_fixed_across_the_three_decodes():
    seen = []

    def decode(z, t):
        seen.append(t)
        return torch.cat([z, t[:, None]], dim=1)

    gen = torch.Generator().manual_seed(0)
    t = torch.rand(8, generator=gen, dtype=torch.float64)
    c = curvature_penalty(decode, _points(gen, 8, 2), sphere_steps(8, 2, 1e-3, gen, dtype=torch.float64), t)
    assert len(seen) == 3 and all(torch.equal(s, t) for s in seen)
    assert c.item() < 1e-12  # (z, t) -> (z, t) is a straight line in each sample's direction


def test_curvature_gradient_treats_the_lengths_as_constants():
    model = _tiny_decoder(time_input=False, seed=1)
    gen = torch.Generator().manual_seed(5)
    z, h = _points(gen, 32, 2), sphere_steps(32, 2, 1e-1, gen, dtype=torch.float64)
    eps = 1e-10

    def grads(loss):
        model.zero_grad()
        loss.backward()
        return torch.cat([p.grad.flatten() for p in model.decoder.parameters()])

    g_lib = grads(curvature_penalty(model.decode, z, h, div_eps=eps))

    def manual(detach_lengths):
        g0, gp, gm = model.decode(z), model.decode(z + h), model.decode(z - h)
        dp, dm = gp - g0, g0 - gm
        npl, nmi = dp.norm(dim=1, keepdim=True) + eps, dm.norm(dim=1, keepdim=True) + eps
        if detach_lengths:
            npl, nmi = npl.detach(), nmi.detach()
        return ((dp / npl - dm / nmi) / npl).square().sum(dim=1).mean()

    assert torch.allclose(g_lib, grads(manual(True)), rtol=1e-10, atol=1e-12)
    assert not torch.allclose(g_lib, grads(manual(False)), rtol=1e-3)  # the distinction is visible here


@pytest.mark.parametrize("seed", SEEDS)
def test_kl_term_matches_the_closed_form_gaussian_kl(seed):
    gen = torch.Generator().manual_seed(seed)
    mu = torch.randn(50, 3, generator=gen, dtype=torch.float64) * 2
    logvar = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    want = kl_divergence(Normal(mu, (0.5 * logvar).exp()), Normal(torch.zeros_like(mu), torch.ones_like(mu)))
    assert kl_term(mu, logvar).item() == pytest.approx(want.sum(dim=1).mean().item(), rel=1e-12)


def test_kl_term_is_zero_at_the_prior():
    assert kl_term(torch.zeros(10, 3), torch.zeros(10, 3)).item() == 0.0


def test_reconstruction_loss_is_the_mean_squared_norm():
    x, y = torch.tensor([[1.0, 2.0], [0.0, 0.0]]), torch.tensor([[1.0, 0.0], [3.0, 4.0]])
    assert reconstruction_loss(x, y).item() == pytest.approx((4.0 + 25.0) / 2)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("dim", [1, 3])
def test_sphere_steps_have_the_radius_as_length_and_uniform_directions(seed, dim):
    gen = torch.Generator().manual_seed(seed)
    h = sphere_steps(20000, dim, 0.37, gen, dtype=torch.float64)
    assert h.shape == (20000, dim)
    assert torch.allclose(h.norm(dim=1), torch.full((20000,), 0.37, dtype=torch.float64), rtol=1e-12)
    u = (h / 0.37).numpy()
    assert np.abs(u.mean(axis=0)).max() < 0.03  # ~ 6 standard errors
    assert np.abs(np.cov(u, rowvar=False) - np.eye(dim) / dim).max() < 0.03


def test_sphere_steps_repeat_with_the_same_generator_seed():
    a = sphere_steps(5, 3, 1.0, torch.Generator().manual_seed(9))
    b = sphere_steps(5, 3, 1.0, torch.Generator().manual_seed(9))
    assert torch.equal(a, b) and a.dtype == torch.float32


def test_encoder_and_decoder_shapes_and_the_time_input():
    model = VAE(VAEConfig(data_dim=7, latent_dim=3, hidden=(8, 8)))
    x, t = torch.randn(5, 7), torch.rand(5)
    mu, logvar = model.encode(x, t)
    assert mu.shape == logvar.shape == (5, 3)
    assert model.decode(mu, t).shape == (5, 7)
    with pytest.raises(ValueError, match="time input is required"):
        model.decode(mu)
    assert VAE(VAEConfig(time_input=False, hidden=(8,))).decode(torch.zeros(2, 3)).shape == (2, 7)


def test_config_defaults_are_the_papers_trajectory_model():
    c = VAEConfig()
    assert (c.data_dim, c.latent_dim, c.hidden, c.beta, c.gamma, c.curv_samples) == (7, 3, (1000,), 1e-3, 1e-3, 512)
    assert c.family == "curvvae" and c.time_input and c.curv_step_jitter == (1.0, 2.0)


@pytest.mark.parametrize("field,value", [
    ("data_dim", 0), ("latent_dim", 0), ("hidden", ()), ("hidden", (0,)), ("beta", -1.0), ("gamma", -1e-3),
    ("curv_samples", 1), ("curv_step", 0.0), ("curv_step_jitter", (2.0, 1.0)), ("curv_step_jitter", (0.0, 1.0)),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
    name = "hidden widths" if field == "hidden" else field
    with pytest.raises(ValueError, match=name):
        VAEConfig(**{field: value})


def test_config_round_trips_through_a_dict_and_rejects_unknown_fields():
    c = VAEConfig(hidden=(32, 16), gamma=0.0, time_input=False)
    assert VAEConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="unknown VAE config field.*'widths'"):
        VAEConfig.from_dict({**c.to_dict(), "widths": [3]})
