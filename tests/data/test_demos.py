"""Normaliser (the paper's scaling) and the DemoSet file format: exact inverses, safe loading."""

import zipfile

import numpy as np
import pytest

from curvvae.data.demos import FORK_POSE_KINDS, DataError, DemoSet, Normaliser

SEEDS = [0, 1, 2]


def _cloud(seed, kinds, P=500):
    """Poses with a different, known spread per dimension."""
    rng = np.random.default_rng(seed)
    std = rng.uniform(0.01, 0.5, size=len(kinds))
    return rng.normal(size=(P, len(kinds))) * std + rng.normal(size=len(kinds))


@pytest.mark.parametrize("seed", SEEDS)
def test_positions_are_scaled_by_the_largest_position_variance_and_quaternions_by_016_of_it(seed):
    kinds = FORK_POSE_KINDS
    x = _cloud(seed, kinds)
    n = Normaliser.fit(x, kinds)
    s = 1.0 / np.sqrt(x[:, :3].var(axis=0).max())
    assert np.allclose(n.scale[:3], s, rtol=1e-12) and np.allclose(n.scale[3:], 0.16 * s, rtol=1e-12)
    assert np.allclose(n.mean, x.mean(axis=0), rtol=1e-12)
    xn = n.forward(x)
    assert np.allclose(xn.mean(axis=0), 0.0, atol=1e-12)
    assert xn[:, :3].var(axis=0).max() == pytest.approx(1.0, rel=1e-12)


def test_other_channels_get_unit_variance_and_a_constant_one_keeps_the_position_scale():
    kinds = ("position", "position", "other", "other")
    x = _cloud(3, kinds)
    x[:, 3] = 0.25  # a gripper that never moved
    n = Normaliser.fit(x, kinds)
    s = 1.0 / np.sqrt(x[:, :2].var(axis=0).max())
    assert n.scale[2] == pytest.approx(1.0 / x[:, 2].std(), rel=1e-12)
    assert n.scale[3] == pytest.approx(s, rel=1e-12)


def test_a_set_without_positions_takes_s_from_its_largest_variance():
    kinds = ("quaternion",) * 4
    x = _cloud(4, kinds)
    n = Normaliser.fit(x, kinds)
    assert np.allclose(n.scale, 0.16 / np.sqrt(x.var(axis=0).max()), rtol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kinds", [FORK_POSE_KINDS, ("position",) * 3, FORK_POSE_KINDS + ("other",)])
def test_forward_then_inverse_is_the_identity(seed, kinds):
    x = _cloud(seed, kinds)
    n = Normaliser.fit(x, kinds)
    y = np.random.default_rng(seed + 10).normal(size=(4, 9, len(kinds)))  # any shape (..., D)
    assert np.allclose(n.inverse(n.forward(x)), x, rtol=0, atol=1e-9)
    assert np.allclose(n.forward(n.inverse(y)), y, rtol=0, atol=1e-9)
    assert Normaliser.from_dict(n.to_dict()).scale.tolist() == n.scale.tolist()


def test_fit_refuses_too_few_or_constant_poses():
    with pytest.raises(DataError, match="at least 2 poses"):
        Normaliser.fit(np.zeros((1, 7)), FORK_POSE_KINDS)
    with pytest.raises(DataError, match="zero variance"):
        Normaliser.fit(np.ones((10, 7)), FORK_POSE_KINDS)


@pytest.mark.parametrize("d,match", [({"mean": [0.0], "scale": [0.0]}, "scale positive"),
                                     ({"mean": [0.0, 1.0], "scale": [1.0]}, "equal 1-D shapes"),
                                     ({"scale": [1.0]}, "malformed")])
def test_malformed_normaliser_dicts_are_data_errors(d, match):
    with pytest.raises(DataError, match=match):
        Normaliser.from_dict(d)


def test_save_then_load_keeps_every_field(make_demos, tmp_path):
    demos = make_demos(FORK_POSE_KINDS + ("other",), n=5, T=7, seed=2)
    path = tmp_path / "d.npz"
    demos.save(path)
    back = DemoSet.load(path)
    assert np.array_equal(back.poses, demos.poses) and np.array_equal(back.t, demos.t)
    assert (back.names, back.kinds, back.ids, back.meta) == (demos.names, demos.kinds, demos.ids, demos.meta)
    assert np.array_equal(back.normaliser.mean, demos.normaliser.mean)
    assert np.array_equal(back.normaliser.scale, demos.normaliser.scale)
    assert back.fingerprint() == demos.fingerprint()
    assert not list(tmp_path.glob("*.tmp"))


def test_fingerprint_changes_with_the_data(make_demos):
    a = make_demos(("position",) * 3, seed=0)
    b = make_demos(("position",) * 3, seed=1)
    assert a.fingerprint() != b.fingerprint() and a.fingerprint() == a.subset(range(len(a.ids))).fingerprint()


def _corrupt_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _foreign(path):
    np.savez(path, weights=np.zeros(3))


def _wrong_format(path):
    np.savez(path, poses=np.zeros((2, 3, 1)), t=np.zeros(3), names=np.array(["a"]), kinds=np.array(["other"]),
             ids=np.array(["a", "b"]), meta=np.array('{"format": "someone.else/2"}'))


def _text(path):
    path.write_text("poses,t\n1,2\n")


@pytest.mark.parametrize("damage,match", [(_corrupt_byte, "not a readable"), (_truncate, "not a readable"),
                                          (_foreign, "missing array"), (_wrong_format, "format 'someone.else/2'"),
                                          (_text, "not an .npz demonstration set")])
def test_a_damaged_or_foreign_file_is_a_data_error_naming_it(make_demos, tmp_path, damage, match):
    path = tmp_path / "d.npz"
    make_demos(FORK_POSE_KINDS).save(path)
    damage(path)
    with pytest.raises(DataError, match=match) as info:
        DemoSet.load(path)
    assert str(path) in str(info.value)


class _Bomb:
    """Unpickling this would create a marker file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_an_npz_with_pickled_objects_is_refused_without_running_them(make_demos, tmp_path):
    demos = make_demos(FORK_POSE_KINDS)
    marker = tmp_path / "pwned"
    path = tmp_path / "d.npz"
    bomb = np.empty(1, dtype=object)
    bomb[0] = _Bomb(marker)
    np.savez(path, poses=bomb, t=demos.t, names=np.array(demos.names), kinds=np.array(demos.kinds),
             ids=np.array(demos.ids), meta=np.array('{"format": "curvvae.demoset/1"}'))
    with zipfile.ZipFile(path) as z:
        assert b"pwned" in z.read("poses.npy")  # the payload really is in there
    with pytest.raises(DataError, match=str(path)):
        DemoSet.load(path)
    assert not marker.exists()


def test_missing_file_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        DemoSet.load(tmp_path / "nope.npz")


@pytest.mark.parametrize("change,match", [
    (dict(kinds=("position",) * 6 + ("velocity",)), "unknown pose kind 'velocity'"),
    (dict(kinds=("quaternion",) * 3 + ("position",) + ("quaternion",) + ("position",) * 2), "4 consecutive"),
    (dict(ids=("a",)), "ids has 1 entries"),
    (dict(t=np.zeros(3)), "t has shape"),
])
def test_inconsistent_sets_are_rejected(make_demos, change, match):
    d = make_demos(FORK_POSE_KINDS, n=4, T=5)
    fields = dict(poses=d.poses, t=d.t, names=d.names, kinds=d.kinds, ids=d.ids, normaliser=d.normaliser)
    with pytest.raises(DataError, match=match):
        DemoSet(**{**fields, **change})


def test_non_finite_poses_are_rejected(make_demos):
    d = make_demos(FORK_POSE_KINDS, n=4, T=5)
    poses = d.poses.copy()
    poses[1, 2, 3] = np.nan
    with pytest.raises(DataError, match="NaN or inf"):
        DemoSet(poses, d.t, d.names, d.kinds, d.ids, d.normaliser)
