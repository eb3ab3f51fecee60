"""The samplers: curvature points follow the batch's embeddings, degenerate batches survive."""

import numpy as np
import pytest

from curvvae.models import fused
from tests.sampling_oracle import BatchSampler

SAMPLERS = [BatchSampler, "c"]  # the numpy oracle and the C sampler training draws through


def _sampler(kind, data, times, batch, m, seed=0):
    cls = fused.CSampler if kind == "c" else kind
    return cls(data, times, batch, 3, m, seed)


@pytest.mark.parametrize("kind", SAMPLERS)
def test_curvature_points_reproduce_the_embeddings_mean_and_covariance(kind):
    rng = np.random.default_rng(0)
    s = _sampler(kind, rng.normal(size=(4, 8, 7)), np.linspace(0, 1, 8), 400, 40000)
    s.sample_batch()
    A = rng.normal(size=(3, 3))
    z = (rng.normal(size=(400, 3)) @ A + rng.normal(size=3) * 3).astype(np.float32)
    s.sample_curvature(z, 1e-3, (1.0, 2.0), 1e-8)
    emb = np.concatenate([z, s.xin[:, -1:]], 1).astype(np.float64)  # latents with their times
    pts = s.points.astype(np.float64)
    assert np.allclose(pts.mean(0), emb.mean(0), atol=0.05)
    assert np.allclose(np.cov(pts, rowvar=False), np.cov(emb, rowvar=False), atol=0.1 * np.abs(np.cov(emb, rowvar=False)).max())


@pytest.mark.parametrize("kind", SAMPLERS)
def test_curvature_points_survive_a_degenerate_batch(kind):
    s = _sampler(kind, np.ones((40, 7)), None, 16, 100)
    s.sample_batch()
    s.sample_curvature(np.ones((16, 3), np.float32), 1e-3, (1.0, 2.0), 1e-8)  # zero covariance
    assert np.isfinite(s.points).all() and np.abs(s.points - 1).max() < 1e-2
