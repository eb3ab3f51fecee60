"""fit(): any pose layout, any family; the latent statistics stored with a model."""

import numpy as np
import pytest

from curvvae.data.demos import FORK_POSE_KINDS
from curvvae.fit import fit, latent_stats
from curvvae.models import fused
from curvvae.train import TrainConfig

TINY = dict(hidden=(32,), train=TrainConfig(batches=30, batch_size=16, log_every=10), progress=False)
LAYOUTS = {"positions only (D=3)": ("position",) * 3, "pose + gripper (D=8)": FORK_POSE_KINDS + ("other",)}


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("family", ["pca", "curvvae"])
@pytest.mark.parametrize("setting", ["trajectory", "pose"])
def test_any_pose_layout_trains_and_decodes(make_demos, layout, family, setting):
    kinds = LAYOUTS[layout]
    demos = make_demos(kinds, n=10, T=8)
    r = fit(demos, family, setting, latent_dim=2, train_points=40, **TINY)
    assert np.isfinite(r.metrics["train_rmse"]) and r.model.data_dim == len(kinds)
    out = r.model.decode(np.zeros((2, 2)), n=5)
    assert out.shape == ((2, 5, len(kinds)) if setting == "trajectory" else (2, len(kinds)))


@pytest.mark.parametrize("setting", ["trajectory", "pose"])
def test_pca_with_zero_latent_dims_is_the_mean_model(small_demos, setting):
    r = fit(small_demos, "pca", setting, latent_dim=0)
    assert np.isfinite(r.metrics["train_rmse"]) and latent_stats(r.model, small_demos, r.split)["mean"] == []


def test_a_vae_fit_says_which_kernel_build_and_threads_trained_it(tiny_fits):
    vae, pca = tiny_fits["curvvae", "trajectory"], tiny_fits["pca", "trajectory"]
    assert vae.fused and vae.kernel_variant == fused.variant() and vae.threads >= 1
    assert (pca.kernel_variant, pca.threads) == (None, None)


def test_latent_stats_describe_the_training_embeddings(tiny_fits, small_demos):
    r = tiny_fits["pca", "trajectory"]
    st = latent_stats(r.model, small_demos, r.split)
    assert st["count"] == len(r.split.train) and st["per"] == "demonstration"
    assert np.allclose(st["mean"], 0.0, atol=1e-10) and np.allclose(np.diag(st["cov"]), 1.0)  # whitened


@pytest.mark.parametrize("family,kwargs,match", [("betavae", dict(gamma=0.1), "gamma must be 0"),
                                                 ("curvvae", dict(gamma=0.0), "gamma > 0"),
                                                 ("gan", {}, "unknown model family")])
def test_bad_family_settings_are_rejected(small_demos, family, kwargs, match):
    with pytest.raises(ValueError, match=match):
        fit(small_demos, family, **kwargs, **TINY)
