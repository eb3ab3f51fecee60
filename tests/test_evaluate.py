"""The paper's RMSE and its splits."""

import numpy as np
import pytest

from curvvae.data.demos import DataError
from curvvae.evaluate import Split, evaluate, make_split, rmse, split_data
from curvvae.fit import fit


def test_pose_split_draws_200_training_poses_and_tests_on_all_others(small_demos):
    s = make_split(small_demos, "pose", seed=3)
    total = small_demos.poses.shape[0] * small_demos.poses.shape[1]
    assert len(s.train) == 200 and len(s.test) == total - 200
    assert sorted(s.train + s.test) == list(range(total))
    assert make_split(small_demos, "pose", seed=3) == s and make_split(small_demos, "pose", seed=4) != s


@pytest.mark.parametrize("fraction", [0.0, 0.2, 0.5])
def test_trajectory_split_sizes_follow_the_test_fraction(small_demos, fraction):
    n = len(small_demos.ids)
    s = make_split(small_demos, "trajectory", seed=0, test_fraction=fraction)
    assert len(s.test) == round(fraction * n) and sorted(s.train + s.test) == list(range(n))
    assert Split.from_dict(s.to_dict()) == s


@pytest.mark.parametrize("kwargs,match", [(dict(setting="pose", train_points=0), "train_points"),
                                          (dict(setting="trajectory", test_fraction=1.0), "test_fraction"),
                                          (dict(setting="trajectory", test_fraction=0.99), "need at least 2")])
def test_impossible_splits_are_data_errors(small_demos, kwargs, match):
    with pytest.raises(DataError, match=match):
        make_split(small_demos, **kwargs)


def test_split_data_picks_demonstrations_or_flat_poses(small_demos):
    x = small_demos.normalised()
    pose = make_split(small_demos, "pose")
    assert np.array_equal(split_data(x, pose, "train")[0], x.reshape(-1, 7)[pose.train[0]])
    traj = make_split(small_demos, "trajectory")
    assert split_data(x, traj, "test").shape == (len(traj.test), 64, 7)


@pytest.mark.parametrize("setting", ["pose", "trajectory"])
def test_a_perfect_model_has_zero_rmse(make_demos, setting):
    demos = make_demos(("position",) * 3, n=12, T=6)
    # full rank on its own training data: 3-D poses, or 12 trajectories spanning an 11-D subspace
    latent = 3 if setting == "pose" else 11
    r = fit(demos, "pca", setting, latent_dim=latent, test_fraction=0.0, train_points=60)
    assert r.metrics["train_rmse"] < 1e-10


def test_pca_rmse_matches_a_hand_computation(make_demos):
    demos = make_demos(("position",) * 2, n=6, T=4, seed=5)
    r = fit(demos, "pca", "trajectory", latent_dim=1, test_fraction=0.0)
    x = demos.normalised().reshape(6, -1)  # whole trajectories as vectors
    centred = x - x.mean(axis=0)
    u, s, vt = np.linalg.svd(centred, full_matrices=False)
    recon = x.mean(axis=0) + (centred @ vt[:1].T) @ vt[:1]
    want = np.sqrt(np.sum((recon - x) ** 2) / (6 * 4))  # mean over points (each sample a point)
    assert r.metrics["train_rmse"] == pytest.approx(want, rel=1e-10)
    assert want == pytest.approx(np.sqrt(np.sum(s[1:] ** 2) / 24), rel=1e-10)


def test_vae_rmse_averages_over_every_pair_of_times(tiny_fits, small_demos):
    """Each sample embedded on its own and decoded at every time of its demonstration."""
    model = tiny_fits["curvvae", "trajectory"].model
    x = model.normaliser.forward(small_demos.poses[:2])
    T = x.shape[1]
    z = model.encode_normalised(x, small_demos.t)  # (2, T, L)
    errs = []
    for n in range(2):
        for a in range(T):
            errs.append(np.sum((model.decode_normalised(z[n, a], times=small_demos.t)[0] - x[n]) ** 2, axis=-1))
    assert rmse(model, x, small_demos.t, chunk=1) == pytest.approx(np.sqrt(np.mean(errs)), rel=1e-9)


def test_evaluate_without_a_split_treats_everything_as_test(tiny_fits, small_demos):
    m = evaluate(tiny_fits["pca", "pose"].model, small_demos)
    assert m["train_rmse"] is None and m["n_test"] == small_demos.poses.shape[0] * 64 and m["test_rmse"] > 0


def test_evaluate_refuses_data_of_another_layout(tiny_fits, make_demos):
    with pytest.raises(DataError, match="D=7"):
        evaluate(tiny_fits["pca", "trajectory"].model, make_demos(("position",) * 3))


def test_decoder_range_measures_how_far_the_decoder_leaves_unit_quaternions():
    from pathlib import Path

    import curvvae
    from curvvae import artifact
    from curvvae.evaluate import decoder_range

    m = artifact.load(Path(curvvae.__file__).parent / "default_models" / "banana-authors")
    rows = decoder_range(m, [0, 3, 10], directions=32)
    assert [r["radius"] for r in rows] == [0.0, 3.0, 10.0] and rows[0]["start_offset_mm_median"] == 0.0
    err = [r["quat_norm_error_median"] for r in rows]
    assert err[0] < 0.01 and err[2] > 5 * err[1]  # near unit length inside the prior's mass, far off at |z| = 10
    assert all(r["quat_norm_error_p95"] >= r["quat_norm_error_median"] for r in rows)
    assert rows == decoder_range(m, [0, 3, 10], directions=32)  # seeded
