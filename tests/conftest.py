"""Shared fixtures: synthetic raw/clean sets, any-D demonstration sets, tiny trained models.

Everything here is small enough for a 2-core machine: the trained models are
one hidden layer of 32 units and a few dozen batches.
"""

import numpy as np
import pytest
import torch

from curvvae.data.clean import clean_dataset
from curvvae.data.demos import DemoSet
from curvvae.data.synth import synthesize
from curvvae.fit import fit
from curvvae.train import TrainConfig

# torch's OpenMP pool on 2 cores makes tiny autograd steps 10-20x slower and erratic;
# the tests measure behaviour, not speed, so they run torch single-threaded.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def small_raw(tmp_path_factory):
    """4 subjects: the smallest set that still has a left-to-right subject."""
    d = tmp_path_factory.mktemp("small_raw")
    synthesize(d, subjects=4, seed=7)
    return d


@pytest.fixture(scope="session")
def small_clean(small_raw):
    return clean_dataset(small_raw)


@pytest.fixture(scope="session")
def default_clean(tmp_path_factory):
    d = tmp_path_factory.mktemp("default_raw")
    synthesize(d, subjects=12, seed=0)
    return clean_dataset(d)


@pytest.fixture(scope="session")
def small_demos(small_clean) -> DemoSet:
    """38 cleaned fork demonstrations x 64 samples x 7 (xyz + quaternion), metric units."""
    return small_clean.demos


def _make_demos(kinds, n=12, T=16, seed=0) -> DemoSet:
    """Smooth random demonstrations with any pose layout; quaternion blocks are unit and one-signed."""
    rng = np.random.default_rng(seed)
    kinds = tuple(kinds)
    t = np.linspace(0.0, 1.0, T)
    D = len(kinds)
    # a few smooth basis curves mixed with random weights per demonstration
    basis = np.stack([np.ones(T), t, t ** 2, np.sin(np.pi * t)])  # (4, T)
    weights = rng.normal(size=(n, 4, D)) * np.array([1.0, 0.05, 0.03, 0.02])[None, :, None]
    poses = np.einsum("kt,nkd->ntd", basis, weights)
    if "quaternion" in kinds:
        i = kinds.index("quaternion")
        q = poses[..., i:i + 4] * 0.2 + np.array([1.0, 0.0, 0.0, 0.0])
        poses[..., i:i + 4] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    names = tuple(f"d{j}" for j in range(D))
    return DemoSet.from_poses(poses, t, names, kinds, [f"demo{j}" for j in range(n)], meta={"source": "test"})


@pytest.fixture(scope="session")
def make_demos():
    """Factory: make_demos(kinds, n=12, T=16, seed=0) -> DemoSet."""
    return _make_demos


TINY = dict(hidden=(32,), train=TrainConfig(batches=40, batch_size=32, lr=3e-3, log_every=10), progress=False)


@pytest.fixture(scope="session")
def tiny_fits(small_demos):
    """One tiny trained model per family and setting on the small set: {(family, setting): FitResult}."""
    out = {}
    for family in ("curvvae", "betavae", "pca"):
        for setting in ("trajectory", "pose"):
            out[family, setting] = fit(small_demos, family, setting, **TINY)
    return out
