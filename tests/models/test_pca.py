"""The PCA baseline: exact at full rank, whitened latents, the 0-D mean model, shape checks."""

import numpy as np
import pytest

from curvvae.models.pca import PCA, PCAConfig

SEEDS = [0, 1, 2]


def _poses(seed, P=60, D=7):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(P, D)) @ rng.normal(size=(D, D)) + rng.normal(size=D)


def _trajectories(seed, N=10, T=8, D=3):
    return np.random.default_rng(seed).normal(size=(N, T, D))


@pytest.mark.parametrize("seed", SEEDS)
def test_full_rank_pose_pca_reconstructs_exactly(seed):
    x = _poses(seed)
    pca = PCA.fit(PCAConfig(data_dim=7, latent_dim=7, time_input=False), x)
    assert np.allclose(pca.decode(pca.encode(x)), x, atol=1e-10)


@pytest.mark.parametrize("seed", SEEDS)
def test_full_rank_trajectory_pca_reconstructs_exactly(seed):
    x = _trajectories(seed)  # 10 trajectories span a 9-D affine subspace
    pca = PCA.fit(PCAConfig(data_dim=3, latent_dim=9, n_times=8), x)
    back = pca.decode(pca.encode(x))
    assert back.shape == x.shape and np.allclose(back, x, atol=1e-10)


@pytest.mark.parametrize("seed", SEEDS)
def test_latents_are_whitened_on_the_training_data(seed):
    x = _poses(seed, P=200)
    z = PCA.fit(PCAConfig(data_dim=7, latent_dim=3, time_input=False), x).encode(x)
    assert np.allclose(z.mean(axis=0), 0.0, atol=1e-10)
    assert np.allclose(np.cov(z, rowvar=False), np.eye(3), atol=1e-10)


@pytest.mark.parametrize("seed", SEEDS)
def test_components_are_orthonormal_and_ordered_by_variance(seed):
    pca = PCA.fit(PCAConfig(data_dim=7, latent_dim=4, time_input=False), _poses(seed))
    assert np.allclose(pca.components @ pca.components.T, np.eye(4), atol=1e-12)
    assert np.all(np.diff(pca.scales) <= 0)


def test_truncated_pca_reconstruction_error_is_the_dropped_variance():
    x = _poses(4, P=300)
    pca = PCA.fit(PCAConfig(data_dim=7, latent_dim=2, time_input=False), x)
    err = np.sum((pca.decode(pca.encode(x)) - x) ** 2) / (len(x) - 1)
    eig = np.sort(np.linalg.eigvalsh(np.cov(x, rowvar=False)))[::-1]
    assert err == pytest.approx(eig[2:].sum(), rel=1e-9)


def test_zero_latent_dims_give_the_mean():
    x = _trajectories(1)
    pca = PCA.fit(PCAConfig(data_dim=3, latent_dim=0, n_times=8), x)
    z = pca.encode(x)
    assert z.shape == (10, 0)
    assert np.allclose(pca.decode(z), x.mean(axis=0)[None], atol=1e-12)


def test_constant_data_keeps_unit_scales_instead_of_dividing_by_zero():
    x = np.ones((5, 3))
    pca = PCA.fit(PCAConfig(data_dim=3, latent_dim=2, time_input=False), x)
    assert np.all(pca.scales == 1.0) and np.all(np.isfinite(pca.encode(x)))


def test_fit_refuses_more_dims_than_the_data_supports():
    with pytest.raises(ValueError, match="needs more than 3 samples"):
        PCA.fit(PCAConfig(data_dim=7, latent_dim=3, time_input=False), _poses(0, P=3))
    with pytest.raises(ValueError, match="latent_dim 8 exceeds"):
        PCA.fit(PCAConfig(data_dim=7, latent_dim=8, time_input=False), _poses(0, P=20))


def test_wrong_data_shapes_are_rejected():
    traj = PCA.fit(PCAConfig(data_dim=3, latent_dim=2, n_times=8), _trajectories(0))
    with pytest.raises(ValueError, match=r"expected trajectories \(N, 8, 3\)"):
        traj.encode(np.zeros((2, 9, 3)))
    pose = PCA.fit(PCAConfig(data_dim=7, latent_dim=2, time_input=False), _poses(0))
    with pytest.raises(ValueError, match=r"expected poses \(P, 7\)"):
        pose.encode(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="expected"):
        PCA(PCAConfig(data_dim=3, latent_dim=2, time_input=False), np.zeros(3), np.zeros((2, 4)), np.ones(2))


@pytest.mark.parametrize("kwargs,field", [({"data_dim": 0}, "data_dim"), ({"latent_dim": -1}, "latent_dim"),
                                          ({"n_times": 1}, "n_times")])
def test_config_rejects_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PCAConfig(**kwargs)


def test_config_round_trips_and_rejects_unknown_fields():
    c = PCAConfig(data_dim=8, latent_dim=0, n_times=5)
    assert PCAConfig.from_dict(c.to_dict()) == c and c.vector_dim == 40 and c.family == "pca"
    with pytest.raises(ValueError, match="unknown PCA config field"):
        PCAConfig.from_dict({"rank": 3})
