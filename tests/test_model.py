"""LatentModel: latents in, metric trajectories with unit quaternions out; bad requests are ValueErrors."""

import dataclasses

import numpy as np
import torch
import pytest

from curvvae.model import MAX_WAYPOINTS, LatentModel

FAMILIES = ["curvvae", "betavae", "pca"]


@pytest.fixture(params=FAMILIES)
def traj_model(request, tiny_fits) -> LatentModel:
    return tiny_fits[request.param, "trajectory"].model


@pytest.fixture(params=FAMILIES)
def pose_model(request, tiny_fits) -> LatentModel:
    return tiny_fits[request.param, "pose"].model


def _latents(seed, k=5, dim=3):
    return np.random.default_rng(seed).normal(size=(k, dim))


def test_decode_gives_k_trajectories_of_64_waypoints_by_default(traj_model):
    out = traj_model.decode(_latents(0))
    assert out.shape == (5, 64, 7) and np.all(np.isfinite(out))
    assert traj_model.decode(_latents(0), n=10).shape == (5, 10, 7)
    assert traj_model.decode(np.zeros(3)).shape == (1, 64, 7)  # one latent may be given flat


def test_decode_is_in_metric_units_with_the_normalisation_inverted(traj_model, small_demos):
    z = _latents(1)
    norm = traj_model.decode_normalised(z, n=64)
    metric = traj_model.decode(z, n=64)
    assert np.allclose(metric[..., :3], traj_model.normaliser.inverse(norm)[..., :3], rtol=0, atol=1e-12)
    # metric positions are on the data's scale (centimetres around the data's mean), not normalised ones
    spread = small_demos.poses[..., :3].std()
    assert np.abs(metric[..., :3] - small_demos.poses[..., :3].mean(axis=(0, 1))).max() < 50 * spread


def test_decoded_quaternions_are_unit_and_in_the_training_hemisphere(traj_model, small_demos):
    q = traj_model.decode(_latents(2, k=20) * 3)[..., 3:]
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    ref = small_demos.poses[..., 3:].reshape(-1, 4).mean(axis=0)
    assert np.all(q @ ref >= 0)


def test_to_metric_flips_a_quaternion_from_the_far_hemisphere(traj_model):
    mean = traj_model.normaliser.mean.copy()
    pose = mean.copy()
    pose[3:] = -mean[3:] / np.linalg.norm(mean[3:])  # the same rotation, the other sign
    back = traj_model.to_metric(traj_model.normaliser.forward(pose[None]))[0]
    assert np.allclose(back[3:], mean[3:] / np.linalg.norm(mean[3:]), atol=1e-12)
    assert np.allclose(back[:3], mean[:3], atol=1e-12)


def test_pose_models_decode_to_single_poses(pose_model):
    out = pose_model.decode(_latents(3))
    assert out.shape == (5, 7)
    assert np.allclose(np.linalg.norm(out[:, 3:], axis=1), 1.0, atol=1e-12)
    z = pose_model.encode_normalised(pose_model.normaliser.forward(np.zeros((4, 7)) + pose_model.normaliser.mean))
    assert z.shape == (4, 3)


@pytest.mark.parametrize("z,match", [
    (np.zeros((2, 4)), r"shape \(K, 3\)"), (np.zeros(2), r"shape \(K, 3\)"), (np.zeros((1, 1, 3)), r"shape"),
    (np.array([[0.0, np.nan, 0.0]]), "finite"), (np.array([[np.inf, 0.0, 0.0]]), "finite"),
])
def test_bad_latents_are_rejected_with_a_clear_message(traj_model, z, match):
    with pytest.raises(ValueError, match=match):
        traj_model.decode(z)


@pytest.mark.parametrize("n", [0, 1, MAX_WAYPOINTS + 1, 2.5, "64", -3])
def test_waypoint_counts_outside_the_range_are_rejected(traj_model, n):
    with pytest.raises(ValueError, match=rf"waypoints must be an integer in \[2, {MAX_WAYPOINTS}\]"):
        traj_model.decode(np.zeros(3), n=n)


@pytest.mark.parametrize("n", [2, np.int64(7), MAX_WAYPOINTS])
def test_waypoint_counts_at_the_limits_are_accepted(tiny_fits, n):
    assert tiny_fits["betavae", "trajectory"].model.decode(np.zeros(3), n=n).shape == (1, int(n), 7)


def test_pca_decode_at_other_waypoint_counts_interpolates_its_time_grid(tiny_fits):
    model = tiny_fits["pca", "trajectory"].model
    z = _latents(4)
    grid = model.decode_normalised(z, n=64)
    assert np.allclose(grid, model.net.decode(z), atol=1e-12)
    fine = model.decode_normalised(z, n=127)  # every other waypoint is a grid sample, the rest midpoints
    assert np.allclose(fine[:, ::2], grid, atol=1e-12)
    assert np.allclose(fine[:, 1::2], 0.5 * (grid[:, :-1] + grid[:, 1:]), atol=1e-12)
    coarse = model.decode_normalised(z, n=22)  # 21 intervals: every third grid sample
    assert np.allclose(coarse, grid[:, ::3], atol=1e-12)


def test_encoding_shapes_and_trajectory_latents(traj_model, small_demos):
    x = traj_model.normaliser.forward(small_demos.poses[:3])
    per_sample = traj_model.encode_normalised(x, small_demos.t)
    assert per_sample.shape == (3, 64, 3)
    assert np.allclose(traj_model.trajectory_latents(x, small_demos.t), per_sample.mean(axis=1))


def test_a_vae_trajectory_model_needs_times_to_encode(tiny_fits, small_demos):
    with pytest.raises(ValueError, match="needs the sample times"):
        tiny_fits["curvvae", "trajectory"].model.encode_normalised(small_demos.normalised()[:2])


def test_description_properties(tiny_fits):
    m = tiny_fits["curvvae", "trajectory"].model
    assert (m.family, m.latent_dim, m.data_dim, m.is_trajectory_model, m.quat_slice) == \
        ("curvvae", 3, 7, True, slice(3, 7))
    assert not tiny_fits["pca", "pose"].model.is_trajectory_model


def test_unknown_family_is_rejected(tiny_fits):
    m = tiny_fits["pca", "trajectory"].model
    with pytest.raises(ValueError, match="unknown model family 'gan'"):
        LatentModel("gan", m.net, m.normaliser, m.names, m.kinds)


def test_the_trusted_decoder_decodes_as_decode_does_and_says_whether_every_pose_is_finite(traj_model):
    z = _latents(2)
    poses, finite = traj_model.trusted_decoder()(z, 17)
    assert finite is True and np.array_equal(poses, traj_model.decode(z, 17))
    # a NaN in the de-normalisation (for the fused decoder: in the same C pass) shows in the answer
    nan_mean = traj_model.normaliser.mean.copy()
    nan_mean[2] = np.nan
    broken = LatentModel(traj_model.family, traj_model.net, dataclasses.replace(traj_model.normaliser, mean=nan_mean),
                         traj_model.names, traj_model.kinds)
    poses, finite = broken.trusted_decoder()(z, 5)
    assert finite is False and np.isnan(poses[..., 2]).all()


def test_a_pose_model_has_no_trusted_trajectory_decoder(pose_model):
    with pytest.raises(ValueError, match="pose model has no trajectories"):
        pose_model.trusted_decoder()


def test_fused_and_torch_trajectory_decoders_agree():
    from curvvae import artifact
    from pathlib import Path
    import curvvae

    m = artifact.load(Path(curvvae.__file__).parent / "default_models" / "curvvae")
    z = np.random.default_rng(0).normal(size=(5, 3))
    t = np.linspace(0.0, 1.0, 33)
    fast = m.decode_normalised(z, times=t)
    ref = m._torch_grid(z, t)
    direct = m.net.decode(torch.as_tensor(np.repeat(z, 33, 0), dtype=torch.float32),
                          torch.as_tensor(np.tile(t, 5), dtype=torch.float32)).detach().numpy().reshape(5, 33, -1)
    assert np.allclose(fast, ref, atol=1e-5) and np.allclose(ref, direct, atol=1e-5)
