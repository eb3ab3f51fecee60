"""Training: the loss falls, seeds repeat bitwise, deterministic mode repeats on any core count and kernel
build, the fused kernels agree with autograd, configs are checked."""

import math

import numpy as np
import pytest
import torch

from curvvae.models import fused as fused_kernels
from curvvae.models.vae import VAE, VAEConfig
from curvvae.train import TrainConfig, portable_init, train_vae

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
    weights up to rounding (tests/models/test_fused.py compares the builds), and the same to the bit in
    deterministic mode (below)."""
    x, t = small_demos.normalised(), small_demos.t
    x, t = (x, t) if trajectory else (x.reshape(-1, 7), None)
    a, b = _train(x, t, fused, **kw), _train(x, t, fused, **kw)
    assert a.fused == b.fused == picks_fused
    for (name, p), q in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.equal(p, q), name
    assert a.curve == b.curve
    c = _train(x, t, fused, seed=1, **kw)
    assert not torch.equal(a.model.decoder[0].weight, c.model.decoder[0].weight)


def _deterministic(x, times, fused="on", **kw):
    tc = TrainConfig(batches=8, batch_size=32, lr=3e-3, seed=3, fused=fused, log_every=4, deterministic=True)
    return train_vae(_cfg(time_input=times is not None), tc, x, times, progress=False, **kw)


def _assert_same_bits(a, b):
    for (name, p), q in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.equal(p.view(torch.int32), q.view(torch.int32)), name
    assert a.curve == b.curve


V3_RUNS = fused_kernels.kernels("baseline").cpu_runs("x86-64-v3")
NO_V3 = pytest.mark.skipif(not V3_RUNS, reason="this CPU does not run the x86-64-v3 build (AVX2, FMA)")


@pytest.mark.parametrize("variant,threads", [("baseline", 2), pytest.param("x86-64-v3", 1, marks=NO_V3),
                                             pytest.param("x86-64-v3", 2, marks=NO_V3)])
def test_deterministic_training_gives_the_same_weights_on_any_core_count_and_kernel_build(small_demos, variant,
                                                                                         threads):
    x, t = small_demos.normalised(), small_demos.t
    want = _deterministic(x, t, variant="baseline", threads=1)
    got = _deterministic(x, t, variant=variant, threads=threads)
    assert (want.kernel_variant, want.threads, got.kernel_variant, got.threads) == ("baseline", 1, variant, threads)
    _assert_same_bits(got, want)


def test_deterministic_autograd_training_repeats_on_any_torch_thread_count_and_leaves_torch_as_it_was(small_demos):
    x, t = small_demos.normalised(), small_demos.t
    threads, flag = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    runs = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            runs.append(_deterministic(x, t, fused="off"))
            assert (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()) == (n, flag)
    finally:
        torch.set_num_threads(threads)
    assert not runs[0].fused and runs[0].threads == runs[1].threads == 1  # torch on one thread while it trains
    _assert_same_bits(*runs)


def test_portable_init_draws_torchs_default_distribution_the_same_on_every_machine():
    model = VAE(_cfg(time_input=True))
    portable_init(model, 5)
    first = model.encoder[0].weight.detach().numpy().ravel()[:4]
    # float32 bits pinned: integer draws and single roundings give these on every IEEE-754 machine
    assert [hex(v) for v in first.view(np.uint32)] == ["0x3dd1e100", "0xbea01a28", "0x3b99d858", "0xbcf88e20"]
    for layer in (m for m in model.modules() if isinstance(m, torch.nn.Linear)):
        bound = 1 / math.sqrt(layer.in_features)  # torch's nn.Linear default: U(-bound, bound)
        for p in (layer.weight, layer.bias):
            assert p.abs().max().item() < bound
        assert layer.weight.std().item() == pytest.approx(bound / math.sqrt(3), rel=0.15)
    again, other = VAE(_cfg(time_input=True)), VAE(_cfg(time_input=True))
    portable_init(again, 5)
    portable_init(other, 6)
    assert all(torch.equal(p, q) for p, q in zip(model.parameters(), again.parameters()))
    assert not torch.equal(model.decoder[0].weight, other.decoder[0].weight)
    with pytest.raises(ValueError, match="nn.Linear layers only, not LayerNorm"):
        portable_init(torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.LayerNorm(2)), 0)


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
                                         ("lr", float("inf")), ("fused", "yes"), ("log_every", 0),
                                         ("deterministic", "yes")])
def test_train_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: value})


def test_train_config_defaults_are_the_papers_trajectory_run():
    tc = TrainConfig()
    assert (tc.batches, tc.batch_size, tc.fused) == (3000, 256, "auto") and tc.to_dict()["seed"] == 0
    assert tc.deterministic is False

