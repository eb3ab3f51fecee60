"""Training: the loss falls, seeds repeat bitwise, the fused kernels agree with autograd, configs are checked."""

import pytest
import torch

from curvvae.models.vae import VAEConfig
from curvvae.train import TrainConfig, train_vae

FUSED = ["off", "on"]


def _cfg(**kw):
    return VAEConfig(**{"data_dim": 7, "latent_dim": 3, "hidden": (32,), **kw})


def _train(x, times, fused="off", batches=30, seed=0, **kw):
    tc = TrainConfig(batches=batches, batch_size=32, lr=3e-3, seed=seed, fused=fused, log_every=10)
    return train_vae(_cfg(time_input=times is not None, **kw), tc, x, times, progress=False)


@pytest.mark.parametrize("fused", FUSED)
def test_a_short_run_clearly_reduces_the_reconstruction_loss(small_demos, fused):
    tc = TrainConfig(batches=300, batch_size=32, lr=1e-2, fused=fused, log_every=25)
    r = train_vae(_cfg(hidden=(64,)), tc, small_demos.normalised(), small_demos.t, progress=False)
    recon = r.curve["recon"]
    assert r.curve["batch"][-1] == 300 and len(recon) == 12
    assert recon[-1] < 0.5 * recon[0], recon
    assert r.fused == (fused == "on") and r.final["recon"] == recon[-1]


# Every path train_vae takes: (fused setting, model changes, trajectory setting), with which trainer it picks.
SEED_PATHS = [
    pytest.param("on", {}, True, True, id="fused-trajectory-curvvae"),
    pytest.param("on", {}, False, True, id="fused-pose-curvvae"),
    pytest.param("on", {"gamma": 0.0}, True, True, id="fused-trajectory-betavae"),
    pytest.param("off", {}, True, False, id="autograd-trajectory-curvvae"),
    pytest.param("off", {"gamma": 0.0}, False, False, id="autograd-pose-betavae"),
    pytest.param("auto", {"hidden": (16, 16)}, True, False, id="auto-autograd-two-hidden-layers"),
]


@pytest.mark.parametrize("fused,kw,trajectory,picks_fused", SEED_PATHS)
def test_the_same_seed_gives_bitwise_identical_weights(small_demos, fused, kw, trajectory, picks_fused):
    """Covered: the fused trainer (trajectory and pose settings, CurvVAE and beta-VAE), the autograd trainer
    (fused="off", both settings) and the autograd trainer "auto" picks for an architecture the kernels do not
    run. Every one draws through the C sampler, so nothing here depends on what else is installed. They run
    on this machine's kernel build (fused.variant()); another instruction-set level gives the same draws and
    weights up to rounding (tests/models/test_fused.py compares the builds)."""
    x, t = small_demos.normalised(), small_demos.t
    x, t = (x, t) if trajectory else (x.reshape(-1, 7), None)
    a, b = _train(x, t, fused, **kw), _train(x, t, fused, **kw)
    assert a.fused == b.fused == picks_fused
    for (name, p), q in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.equal(p, q), name
    assert a.curve == b.curve
    c = _train(x, t, fused, seed=1, **kw)
    assert not torch.equal(a.model.decoder[0].weight, c.model.decoder[0].weight)


@pytest.mark.parametrize("kw,picks_fused", [({}, True), ({"hidden": (16, 16)}, False)])
def test_auto_picks_the_trainer_by_the_model_alone(small_demos, kw, picks_fused):
    x, t = small_demos.normalised(), small_demos.t
    auto, explicit = _train(x, t, "auto", **kw), _train(x, t, "on" if picks_fused else "off", **kw)
    assert auto.fused == explicit.fused == picks_fused
    for (name, p), q in zip(auto.model.state_dict().items(), explicit.model.state_dict().values()):
        assert torch.equal(p, q), name


@pytest.mark.parametrize("pose", [False, True])
def test_fused_and_autograd_first_batch_losses_agree(small_demos, pose):
    x = small_demos.normalised()
    x, t = (x.reshape(-1, 7), None) if pose else (x, small_demos.t)
    kw = dict(batches=1, gamma=0.5)
    a, b = _train(x, t, "off", **kw), _train(x, t, "on", **kw)
    assert b.fused and not a.fused
    for k in ("recon", "kl"):
        assert b.curve[k][0] == pytest.approx(a.curve[k][0], rel=1e-5), k
    # Two float32 finite differences with steps of ~1e-3 of the same draws. On unit-scale data each is
    # within 1e-3 of the float64 value (tests/models/test_fused.py pins that); on these demonstrations,
    # whose normalised quaternion components spread up to 2.4, one float32 estimate was measured up to
    # 3.6e-3 from float64 (5 draws at this model's initial weights), so the two paths differ by up to ~5e-3.
    assert b.curve["curvature"][0] == pytest.approx(a.curve["curvature"][0], rel=5e-3)


def test_the_pose_setting_trains(small_demos):
    x = small_demos.normalised().reshape(-1, 7)
    r = _train(x, None, batches=150, fused="auto")
    assert not r.model.config.time_input
    assert r.curve["recon"][-1] < 0.7 * r.curve["recon"][0]


@pytest.mark.parametrize("fused", ["off", "auto"])
def test_gamma_zero_records_zero_curvature(small_demos, fused):
    r = _train(small_demos.normalised(), small_demos.t, fused, gamma=0.0)
    assert all(c == 0.0 for c in r.curve["curvature"])
    assert all(v > 0 for v in r.curve["recon"])


def test_a_curvvae_records_a_positive_curvature(small_demos):
    r = _train(small_demos.normalised(), small_demos.t, "off", gamma=1e-3)
    assert all(c > 0 for c in r.curve["curvature"])


def test_fused_on_is_refused_for_an_architecture_the_kernels_cannot_run(small_demos):
    with pytest.raises(ValueError, match="fused training requested"):
        _train(small_demos.normalised(), small_demos.t, "on", hidden=(16, 16))


def test_setting_and_layout_mismatches_are_rejected(small_demos):
    tc = TrainConfig(batches=1)
    with pytest.raises(ValueError, match="time_input=True needs trajectories"):
        train_vae(_cfg(), tc, small_demos.normalised().reshape(-1, 7), None, progress=False)
    with pytest.raises(ValueError, match="model expects 8"):
        train_vae(_cfg(data_dim=8), tc, small_demos.normalised(), small_demos.t, progress=False)


@pytest.mark.parametrize("field,value", [("batches", 0), ("batch_size", 1), ("lr", 0.0), ("lr", float("nan")),
                                         ("lr", float("inf")), ("fused", "yes"), ("log_every", 0)])
def test_train_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: value})


def test_train_config_defaults_are_the_papers_trajectory_run():
    tc = TrainConfig()
    assert (tc.batches, tc.batch_size, tc.fused) == (3000, 256, "auto") and tc.to_dict()["seed"] == 0

