"""Latent interpretation: rotation axis/angle per latent on a PCA of known rotations; style correlations."""

import math
from pathlib import Path

import numpy as np
import pytest

import curvvae
from curvvae import artifact, fork, interpret
from curvvae.data.demos import FORK_POSE_KINDS, FORK_POSE_NAMES, DataError, DemoSet
from curvvae.data.geometry import quat_from_axis_angle, quat_multiply, quat_slerp
from curvvae.evaluate import make_split
from curvvae.fit import fit, latent_stats
from curvvae.interpret import demo_styles, latent_rotations, relative_rotation, style_correlation
from curvvae.latent_search import SearchConfig, search_tilts

YAW_DEG, PITCH_DEG = 30.0, 10.0  # half-ranges of the uniform yaw and pitch styles
# tines straight down, the prong line along world y (the fork frame turned by bend - 180 deg about its x,
# then 90 deg about the vertical): a pitch about y then tilts the tines by exactly its angle
DOWN_TINES = quat_multiply(quat_from_axis_angle([0, 0, 1], math.pi / 2),
                           quat_from_axis_angle([1, 0, 0], fork.PRONG_BEND_RAD - math.pi))


@pytest.fixture(scope="module")
def models_pca():
    return artifact.load(Path(curvvae.__file__).parent / "default_models" / "pca")


@pytest.fixture(scope="module")
def known():
    """Demonstrations whose start pose is yawed by 30 deg * u about z and pitched by 10 deg * v about y
    ((u, v) an 8 x 8 grid on [-1, 1]^2, so exactly uncorrelated; w an unused random third factor);
    a 2-D PCA of them, with its training latents' stats."""
    rng = np.random.default_rng(11)
    grid = np.linspace(-1, 1, 8)
    n, T = grid.size ** 2, 8
    styles = np.stack([np.repeat(grid, grid.size), np.tile(grid, grid.size), rng.uniform(-1, 1, n)], axis=1)
    q0 = DOWN_TINES
    pitch = quat_from_axis_angle([0, 1, 0], -np.radians(PITCH_DEG) * styles[:, 1])
    yaw = quat_from_axis_angle([0, 0, 1], np.radians(YAW_DEG) * styles[:, 0])
    q = quat_multiply(yaw, quat_multiply(pitch, quat_multiply(quat_from_axis_angle([0, 1, 0], -0.7), q0)))
    poses = np.zeros((n, T, 7))
    poses[..., :3] = rng.normal(0, 1e-5, (n, T, 3))  # positions barely move: the latents are about orientation
    poses[..., 3:] = q[:, None, :]
    demos = DemoSet.from_poses(poses, np.linspace(0, 1, T), FORK_POSE_NAMES, FORK_POSE_KINDS,
                               [f"rec{i}.csv#0" for i in range(n)], meta={"style_truth": styles.tolist()})
    result = fit(demos, "pca", "trajectory", latent_dim=2, progress=False)
    result.model.meta = {"latent_stats": latent_stats(result.model, demos, result.split)}
    return demos, styles, result.model


def test_relative_rotation_recovers_a_known_axis_and_angle():
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(1.0, 179.0)
        q_from = rng.normal(size=4)
        q_from /= np.linalg.norm(q_from)
        q_to = quat_multiply(quat_from_axis_angle(axis, math.radians(angle)), q_from)
        got_axis, got_angle = relative_rotation(q_from, -q_to)  # the sign of a quaternion does not matter
        assert got_angle == pytest.approx(angle, abs=1e-9) and np.allclose(got_axis, axis, atol=1e-9)


def test_each_pca_latent_rotates_the_start_pose_about_the_axis_it_was_built_from(known):
    _, _, model = known
    first, second = latent_rotations(model, delta=1.0)
    std = float(np.std(np.repeat(np.linspace(-1, 1, 8), 8), ddof=1))  # of u and of v over the grid
    # whitened latents: +-1 is +-1 std of the style either way; PCA is linear in the quaternion's components,
    # not in the angles, so its rotations are about the true axes only to a degree or two
    assert first.nearest_axis.startswith("z") and first.off_axis_deg < 2.5
    assert first.angle_deg == pytest.approx(2 * YAW_DEG * std, rel=0.03)
    assert second.nearest_axis.startswith("y") and second.off_axis_deg < 2.5
    assert second.angle_deg == pytest.approx(2 * PITCH_DEG * std, rel=0.03)
    # a pitch about y changes the tilt, a yaw about z turns the azimuth and leaves the tilt
    assert abs(second.tilt_deg[1] - second.tilt_deg[0]) == pytest.approx(second.angle_deg, rel=0.02)
    assert abs(first.tilt_deg[1] - first.tilt_deg[0]) < 1.0
    assert abs(fork.wrap_deg(first.azimuth_deg[1] - first.azimuth_deg[0])) == pytest.approx(first.angle_deg, rel=0.05)
    assert first.start_shift_mm < 0.1


def test_rotations_refuse_a_bad_delta_or_centre(known):
    _, _, model = known
    with pytest.raises(ValueError, match="delta"):
        latent_rotations(model, delta=0.0)
    with pytest.raises(ValueError, match="centre: expected 2 numbers"):
        latent_rotations(model, centre=np.zeros(3))


def test_latents_correlate_with_the_factors_they_encode_and_not_with_an_unused_one(known):
    demos, styles, model = known
    table = style_correlation(model, demos, demo_styles(demos))
    corr = np.abs(np.asarray(table.corr))
    assert table.which == "all" and table.n == 64  # the model's meta has no data fingerprint: every demo counts
    assert corr[0, 0] > 0.99 and corr[1, 1] > 0.99 and corr[0, 1] < 0.05 and corr[1, 0] < 0.05
    assert corr[:, 2].max() < 0.3
    assert table.r2[0] > 0.99 and table.r2[1] > 0.99 and table.r2[2] < 0.1
    assert [f for f, _ in table.best()] == ["s0", "s1"]


def test_on_the_training_data_only_the_training_split_is_correlated(small_demos):
    result = fit(small_demos, "pca", "trajectory", latent_dim=3, progress=False)
    split = make_split(small_demos, "trajectory")
    model = result.model
    model.meta = {"data": {"fingerprint": small_demos.fingerprint()}, "split": result.split.to_dict()}
    table = style_correlation(model, small_demos, demo_styles(small_demos))
    assert table.which == "train" and table.n == len(split.train) < len(small_demos.ids)
    c = np.asarray(table.corr)
    assert c.shape == (3, 3) and np.all(np.abs(c) <= 1.0)
    assert max(table.r2) > 0.7  # the synthetic styles drive the start orientation: a 3-D PCA sees them


def test_styles_come_from_truth_json_by_recording_or_from_the_cleaned_set(known):
    demos, styles, _ = known
    truth = {"recordings": {f"rec{i}.csv": {"style": s.tolist()} for i, s in enumerate(styles)}}
    assert np.array_equal(demo_styles(demos, truth), styles)
    del truth["recordings"]["rec3.csv"]
    with pytest.raises(DataError, match=r"no style for demonstration 'rec3.csv#0'"):
        demo_styles(demos, truth)
    bare = DemoSet(demos.poses, demos.t, demos.names, demos.kinds, demos.ids, demos.normaliser, {})
    with pytest.raises(DataError, match="pass --truth"):
        demo_styles(bare)


# --- motions and the fork frame


def test_motion_quantities_of_a_known_trajectory():
    n = 64
    t = np.linspace(0.0, 1.0, n)
    poses = np.zeros((1, n, 7))
    poses[0, :, 0] = 0.004 * t  # 4 mm forward
    poses[0, :, 1] = 0.01 * np.sin(np.pi * t)  # out 10 mm to the left and back
    poses[0, :, 2] = 0.02 * (1.0 - t) + 0.03 * t ** 2  # from 20 mm down, then up to 30 mm
    turn = quat_multiply(quat_from_axis_angle([1, 0, 0], math.radians(20.0)), DOWN_TINES)
    poses[0, :, 3:] = quat_slerp(DOWN_TINES, turn, t)
    q = interpret.motion_quantities(poses)
    assert q["span_x_mm"][0] == pytest.approx(4.0) and q["span_y_mm"][0] == pytest.approx(10.0, abs=0.02)
    assert q["start_z_mm"][0] == pytest.approx(20.0) and q["end_z_mm"][0] == pytest.approx(30.0)
    lowest = min(0.02 * (1 - s) + 0.03 * s * s for s in t) * 1e3
    assert q["lowest_z_mm"][0] == pytest.approx(lowest) and q["span_z_mm"][0] == pytest.approx(30.0 - lowest)
    assert q["path_mm"][0] == pytest.approx(np.linalg.norm(np.diff(poses[0, :, :3], axis=0), axis=1).sum() * 1e3)
    assert q["rotation_deg"][0] == pytest.approx(20.0) and q["start_tilt_deg"][0] == pytest.approx(0.0, abs=1e-6)
    assert q["centre_line_deg"][0] == pytest.approx(math.degrees(fork.PRONG_BEND_RAD))


def test_tilt_reach_answers_every_target_as_the_search_does_even_beyond_its_batch_size(models_pca):
    targets = list(range(20, 58, 2))  # 19 targets: more than one search's MAX_TARGETS
    reach = interpret.tilt_reach(models_pca, targets, bound=3.0)
    assert [r.target_tilt_deg for r in reach] == [float(t) for t in targets]
    alone = search_tilts(models_pca, [targets[-1]], SearchConfig(bound=3.0)).results[0]
    assert reach[-1] == alone  # each target is searched on its own
    near, far = reach[targets.index(30)], reach[targets.index(44)]
    assert near.reached and far.reached and near.mahalanobis < far.mahalanobis  # steeper lies further out


def test_fork_frame_evidence_reads_the_start_poses(models_pca):
    ev = interpret.fork_frame_evidence(models_pca, samples=100)
    q = fork.start_quats(models_pca, fork.latent_draws(models_pca, 100, 0))
    assert ev["tine_tilt_deg"] == pytest.approx(np.percentile(fork.tilt_deg(q), (5, 50, 95)).tolist())
    assert ev["authors_angle_deg"] == pytest.approx(
        np.percentile(fork.authors_start_angle_deg(q), (5, 50, 95)).tolist())
    assert -90.0 <= ev["level_axis_from_x_deg"] <= 90.0
