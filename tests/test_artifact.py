"""Artifacts: exact round trips; every damaged, foreign or unsafe file is an ArtifactError, never code run."""

import json
import pickle
import shutil

import numpy as np
import pytest

from curvvae import artifact
from curvvae.artifact import META, WEIGHTS, ArtifactError
from curvvae.fit import save_fit
from curvvae.models import fused
from curvvae.train import TrainConfig
from tests.users import modes, private_umask, published

FAMILIES = ["curvvae", "betavae", "pca"]


@pytest.fixture(scope="module")
def saved(tiny_fits, small_demos, tmp_path_factory):
    """One saved trajectory artifact per family: {family: path}."""
    root = tmp_path_factory.mktemp("artifacts")
    return {f: save_fit(tiny_fits[f, "trajectory"], small_demos, root / f, TrainConfig(batches=40))
            for f in FAMILIES}


@pytest.fixture
def copy(saved, tmp_path):
    """A private copy of the curvvae artifact to damage."""
    return shutil.copytree(saved["curvvae"], tmp_path / "a")


@pytest.mark.parametrize("family", FAMILIES)
def test_save_then_load_decodes_identically(saved, tiny_fits, family):
    original = tiny_fits[family, "trajectory"].model
    loaded = artifact.load(saved[family])
    z = np.random.default_rng(0).normal(size=(4, 3))
    assert loaded.family == family and loaded.names == original.names and loaded.kinds == original.kinds
    assert np.array_equal(loaded.decode(z, n=33), original.decode(z, n=33))
    assert np.array_equal(loaded.normaliser.scale, original.normaliser.scale)
    assert loaded.config == original.config


def test_pose_artifacts_round_trip_too(tiny_fits, small_demos, tmp_path):
    fitres = tiny_fits["curvvae", "pose"]
    loaded = artifact.load(save_fit(fitres, small_demos, tmp_path / "p", TrainConfig(batches=40)) / META)
    z = np.zeros((2, 3))
    assert loaded.meta["setting"] == "pose" and np.array_equal(loaded.decode(z), fitres.model.decode(z))


def test_metadata_describes_the_model_and_its_data(saved, small_demos):
    meta = json.loads((saved["curvvae"] / META).read_text())
    assert meta["format"] == artifact.FORMAT and meta["family"] == "curvvae" and meta["setting"] == "trajectory"
    assert meta["architecture"]["hidden"] == [32]
    assert meta["data"]["fingerprint"] == small_demos.fingerprint()
    assert set(meta["split"]["train"]).isdisjoint(meta["split"]["test"])
    assert meta["metrics"]["train_rmse"] > 0 and meta["training"]["batches"] == 40
    assert meta["loss_curve"]["batch"] and (saved["curvvae"] / artifact.CURVE_PNG).is_file()
    assert len(meta["latent_stats"]["mean"]) == 3 and meta["latent_stats"]["source"] == "training"
    assert artifact.source_line(meta) == f"trained on {small_demos.poses.shape[0]} demonstrations" + (
        f" ({meta['data']['source']})" if meta["data"]["source"] else "")


def test_latent_stats_without_a_source_are_training_ones_and_an_unknown_source_is_refused(copy):
    meta = json.loads((copy / META).read_text())
    del meta["latent_stats"]["source"]  # an artifact written before the field existed
    (copy / META).write_text(json.dumps(meta))
    assert artifact.latent_stats_source(artifact.load(copy).meta) == "training"
    meta["latent_stats"]["source"] = "guessed"
    (copy / META).write_text(json.dumps(meta))
    _load_error(copy, "latent_stats source 'guessed'", "'training', 'prior'")


def test_the_training_record_names_the_kernel_build_and_the_threads(saved, tiny_fits):
    fit = tiny_fits["curvvae", "trajectory"]
    meta = artifact.load(saved["curvvae"]).meta
    assert fit.kernel_variant == fused.variant() and fit.threads >= 1
    assert (meta["training"]["kernel_variant"], meta["training"]["threads"]) == (fit.kernel_variant, fit.threads)
    assert artifact.trained_with(meta) == {"deterministic": False, "kernel_variant": fit.kernel_variant,
                                           "threads": fit.threads}
    pca = artifact.load(saved["pca"]).meta  # no kernels train a PCA
    assert "kernel_variant" not in pca["training"]
    assert artifact.trained_with(pca) == {"deterministic": False, "kernel_variant": None, "threads": None}


def test_an_artifact_without_the_training_record_loads_and_a_bad_one_is_refused(copy):
    meta = json.loads((copy / META).read_text())
    for key in ("deterministic", "kernel_variant", "threads"):  # as written before they were recorded
        del meta["training"][key]
    (copy / META).write_text(json.dumps(meta))
    assert artifact.trained_with(artifact.load(copy).meta) == {"deterministic": False, "kernel_variant": None,
                                                               "threads": None}
    for key, value, words in [("threads", 0, "a whole number >= 1"), ("threads", 2.0, "a whole number >= 1"),
                              ("kernel_variant", 3, "a build's name"), ("deterministic", "no", "true or false")]:
        (copy / META).write_text(json.dumps({**meta, "training": {**meta["training"], key: value}}))
        _load_error(copy, f"training.{key} is {value!r}", words)


def test_extra_files_are_written_with_the_artifact_and_plain_names_only(copy, tiny_fits):
    model = tiny_fits["curvvae", "trajectory"].model
    artifact.save(model, copy, {}, extra_files={"LICENSE.txt": b"MIT License\n"})
    assert (copy / "LICENSE.txt").read_bytes() == b"MIT License\n" and artifact.load(copy)
    for name in ("../x.txt", META, ".hidden"):
        with pytest.raises(ArtifactError, match="not a plain new file name"):
            artifact.save(model, copy.parent / "other", {}, extra_files={name: b""})
    assert not (copy.parent / "other").exists()


def _load_error(path, *words):
    with pytest.raises(ArtifactError) as info:
        artifact.load(path)
    msg = str(info.value)
    for w in words:
        assert w in msg, msg
    return msg


def test_truncated_weights_fail_the_checksum(copy):
    w = copy / WEIGHTS
    w.write_bytes(w.read_bytes()[:-100])
    _load_error(copy, str(w), "checksum", "truncated")


def test_one_corrupted_byte_fails_the_checksum(copy):
    w = copy / WEIGHTS
    data = bytearray(w.read_bytes())
    data[-5] ^= 0x01
    w.write_bytes(bytes(data))
    _load_error(copy, str(w), "checksum")


def test_foreign_json_is_not_an_artifact(copy):
    (copy / META).write_text(json.dumps({"format": "other.tool/3", "family": "curvvae"}))
    _load_error(copy, str(copy / META), "format 'other.tool/3'", artifact.FORMAT)


def test_json_that_is_not_json_or_not_an_object(copy):
    (copy / META).write_text("{not json")
    _load_error(copy, "not valid JSON")
    (copy / META).write_text("[1, 2]")
    _load_error(copy, "format 'list'")


@pytest.mark.parametrize("name", [META, WEIGHTS])
def test_a_missing_file_is_named(copy, name):
    (copy / name).unlink()
    _load_error(copy, str(copy / name), "missing")


def test_a_missing_folder_is_named(tmp_path):
    _load_error(tmp_path / "nowhere", "no such artifact folder")


def _edit_meta(path, **changes):
    meta = json.loads((path / META).read_text())
    for k, v in changes.items():
        meta[k] = v(meta[k]) if callable(v) else v
    (path / META).write_text(json.dumps(meta))


def test_architecture_that_does_not_match_the_weights_is_a_shape_error(copy):
    _edit_meta(copy, architecture=lambda a: {**a, "hidden": [16]})  # the checksum covers only the weights
    _load_error(copy, str(copy / WEIGHTS), "tensor", "expected", "(16,")


def test_unknown_family_and_bad_architecture_fields(copy):
    _edit_meta(copy, family="gan")
    _load_error(copy, "unknown family 'gan'")
    _edit_meta(copy, family="curvvae", architecture=lambda a: {**a, "widths": 3})
    _load_error(copy, "bad metadata", "widths")


def test_normalisation_for_another_pose_layout_is_refused(copy):
    _edit_meta(copy, normalisation=lambda n: {**n, "mean": n["mean"][:3], "scale": n["scale"][:3]})
    _load_error(copy, "does not match data_dim 7")


class _Bomb:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_pickle_renamed_to_safetensors_is_never_executed(copy, tmp_path):
    marker = tmp_path / "pwned"
    w = copy / WEIGHTS
    w.write_bytes(pickle.dumps({"encoder.0.weight": _Bomb(marker)}))
    _edit_meta(copy, weights_sha256=artifact._sha256(w))  # a matching checksum: only the format check is left
    _load_error(copy, str(w), "not a readable safetensors file")
    assert not marker.exists()


def test_non_finite_weights_are_refused(copy):
    from safetensors.torch import load_file, save_file
    w = copy / WEIGHTS
    tensors = load_file(str(w))
    tensors["decoder.0.bias"][0] = float("nan")
    save_file(tensors, str(w))
    _edit_meta(copy, weights_sha256=artifact._sha256(w))
    _load_error(copy, "decoder.0.bias", "NaN or inf")


def test_saving_over_a_folder_that_is_not_an_artifact_is_refused(tiny_fits, tmp_path):
    target = tmp_path / "mine"
    target.mkdir()
    (target / "notes.txt").write_text("keep me")
    with pytest.raises(ArtifactError, match="not an artifact folder"):
        artifact.save(tiny_fits["pca", "trajectory"].model, target, {})
    assert [p.name for p in target.iterdir()] == ["notes.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_saving_over_an_artifact_replaces_it(copy, tiny_fits):
    artifact.save(tiny_fits["pca", "trajectory"].model, copy, {})
    assert artifact.load(copy).family == "pca"
    assert not [p for p in copy.parent.iterdir() if p.name.startswith(".")]  # no temp or backup folders left


def test_a_failed_save_leaves_the_previous_artifact_intact(copy, tiny_fits):
    before = {p.name: p.read_bytes() for p in copy.iterdir()}
    with pytest.raises(ValueError):  # NaN is not JSON: fails after the weights were written to the temp folder
        artifact.save(tiny_fits["pca", "trajectory"].model, copy, {"metrics": {"rmse": float("nan")}})
    assert {p.name: p.read_bytes() for p in copy.iterdir()} == before
    assert artifact.load(copy).family == "curvvae"
    assert not [p for p in copy.parent.iterdir() if p.name.startswith(".")]


# --- modes: the model server reads an artifact as another user than its writer

def test_a_saved_artifact_is_readable_by_every_user_whatever_the_writers_umask(tiny_fits, small_demos, tmp_path):
    out = tmp_path / "a"
    with private_umask():
        save_fit(tiny_fits["curvvae", "trajectory"], small_demos, out, TrainConfig(batches=40))
        assert modes(out) == published([META, WEIGHTS, artifact.CURVE_PNG])
        save_fit(tiny_fits["pca", "trajectory"], small_demos, out, None)  # replacing one too
    assert modes(out) == published([META, WEIGHTS])


def test_update_meta_leaves_model_json_readable_by_every_user(copy):
    (copy / META).chmod(0o600)  # as an owner-only writer left it
    with private_umask():
        artifact.update_meta(copy, {"tilt_latents": {"30": [0.0, -1.2, 0.1]}})
    assert modes(copy)[META] == 0o644


# --- metadata added after training (update_meta)

def test_update_meta_adds_tilt_latents_and_the_artifact_still_loads(copy):
    weights = (copy / WEIGHTS).read_bytes()
    old = json.loads((copy / META).read_text())
    new = artifact.update_meta(copy, {"tilt_latents": {"30": [0.0, -1.2, 0.1], "22.5": [1, 2, 3]}})
    loaded = artifact.load(copy)
    assert loaded.meta["tilt_latents"] == {"30": [0.0, -1.2, 0.1], "22.5": [1, 2, 3]} == new["tilt_latents"]
    assert (copy / WEIGHTS).read_bytes() == weights and loaded.meta["weights_sha256"] == old["weights_sha256"]
    assert {k: v for k, v in loaded.meta.items() if k != "tilt_latents"} == old  # nothing else changed
    assert not [p for p in copy.iterdir() if p.name.startswith(".")]  # no temp file left behind


@pytest.mark.parametrize("updates, words", [
    ({"weights_sha256": "0" * 64}, "'weights_sha256' cannot be changed after training"),
    ({"architecture": {}}, "'architecture' cannot be changed after training"),
    ({"tilt_latents": {"30": [0.0, 1.0]}}, "bad tilt_latents (tilt 30: expected a list of 3 finite numbers"),
    ({"tilt_latents": {"30": [0.0, 1.0, True]}}, "expected a list of 3 finite numbers"),
    ({"tilt_latents": {"30.0": [0.0, 1.0, 2.0]}}, "key '30.0': expected a tilt in degrees written like '30'"),
    ({"tilt_latents": {"190": [0.0, 1.0, 2.0]}}, "in [0, 180]"),
    ({"tilt_latents": [[0.0, 1.0, 2.0]]}, "bad tilt_latents (expected a table of tilt (degrees) -> latent, got list)"),
    ({"tilt_latents": {"30": [0.0, float("nan"), 2.0]}}, "not plain JSON"),
    ({"tilt_latent_search": "found"}, "bad tilt_latent_search (expected a JSON object, got str)"),
])
def test_update_meta_refuses_bad_or_forbidden_changes_and_writes_nothing(copy, updates, words):
    before = (copy / META).read_bytes()
    with pytest.raises(ArtifactError) as e:
        artifact.update_meta(copy, updates)
    assert words in str(e.value) and str(copy / META) in str(e.value)
    assert (copy / META).read_bytes() == before


def test_update_meta_refuses_a_damaged_artifact(copy):
    (copy / WEIGHTS).write_bytes((copy / WEIGHTS).read_bytes()[:-8])
    before = (copy / META).read_bytes()
    with pytest.raises(ArtifactError, match="checksum"):
        artifact.update_meta(copy, {"tilt_latents": {}})
    assert (copy / META).read_bytes() == before


def test_a_hand_edited_bad_tilt_latents_table_fails_the_load(copy):
    meta = json.loads((copy / META).read_text())
    meta["tilt_latents"] = {"45": [0.0, 1.0]}
    (copy / META).write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match=r"bad tilt_latents \(tilt 45: expected a list of 3 finite numbers"):
        artifact.load(copy)
