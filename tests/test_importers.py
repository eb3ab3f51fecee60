"""Importing the authors' CurvVAE: decodes as their network does, and every bad file is refused, nothing written.

The tests make their own checkpoint in the authors' layout from the shipped banana-authors
artifact (heads split back into fcmu / fclogvar, the time column unscaled), save it with
torch.save, import it, and compare the artifact with a float64 numpy evaluation of the saved
state dict at the authors' times t = i / 64.
"""

import hashlib
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import curvvae
from curvvae import artifact, importers
from curvvae.importers import CheckpointError
from curvvae.model import _unit_times
from tests.users import modes, private_umask, published

SHIPPED = Path(curvvae.__file__).parent / "default_models" / "banana-authors"
PAPER_LATENTS = [(0.0, -1.2, 0.1), (0.0, -2.3, -1.5), (0.0, -3.4, -3.1)]


def authors_state_dict() -> dict[str, torch.Tensor]:
    """The shipped artifact's weights in the authors' layout and time convention."""
    w = load_file(str(SHIPPED / artifact.WEIGHTS))
    L, D = importers.AUTHORS_LATENT_DIM, importers.AUTHORS_DATA_DIM

    def unscaled(weight, column):
        weight = weight.to(torch.float64).clone()
        weight[:, column] /= importers.TIME_SCALE
        return weight.to(torch.float32)

    return {
        "all_emb_layers.0.weight": unscaled(w["encoder.0.weight"], D), "all_emb_layers.0.bias": w["encoder.0.bias"],
        "fcmu.weight": w["encoder.2.weight"][:L].clone(), "fcmu.bias": w["encoder.2.bias"][:L].clone(),
        "fclogvar.weight": w["encoder.2.weight"][L:].clone(), "fclogvar.bias": w["encoder.2.bias"][L:].clone(),
        "all_recon_layers.0.weight": unscaled(w["decoder.0.weight"], L),
        "all_recon_layers.0.bias": w["decoder.0.bias"],
        "all_recon_layers.1.weight": w["decoder.2.weight"], "all_recon_layers.1.bias": w["decoder.2.bias"],
    }


def save_checkpoint(folder: Path, state, name: str = "model_state_dict.pt") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "LICENSE.txt").write_bytes((SHIPPED / "LICENSE.txt").read_bytes())
    path = folder / name
    torch.save(state, path)
    return path


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """(checkpoint path, its state dict in float64 numpy, the imported artifact)."""
    root = tmp_path_factory.mktemp("authors")
    state = authors_state_dict()
    ckpt = save_checkpoint(root / "src", state)
    result = importers.import_authors(ckpt, root / "banana")
    return ckpt, {k: v.double().numpy() for k, v in state.items()}, result


def numpy_decode(S: dict, z, t) -> np.ndarray:
    """The authors' decoder in float64 at times t, un-normalised with the README's constants."""
    X = np.concatenate([np.repeat(np.asarray(z, dtype=np.float64)[None], len(t), 0), np.asarray(t)[:, None]], 1)
    h = np.maximum(X @ S["all_recon_layers.0.weight"].T + S["all_recon_layers.0.bias"], 0.0)
    y = h @ S["all_recon_layers.1.weight"].T + S["all_recon_layers.1.bias"]
    scale = np.array([importers.AUTHORS_POSITION_SCALE] * 3 + [importers.AUTHORS_QUATERNION_SCALE] * 4)
    mean = np.array(importers.AUTHORS_MEAN)
    x = y / scale + mean
    q = x[:, 3:] / np.linalg.norm(x[:, 3:], axis=1, keepdims=True)
    x[:, 3:] = q * np.where(q @ mean[3:] < 0, -1.0, 1.0)[:, None]  # the training mean's hemisphere
    return x


def numpy_encode_mu(S: dict, x_norm, t) -> np.ndarray:
    X = np.concatenate([x_norm, np.asarray(t)[:, None]], 1)
    h = np.maximum(X @ S["all_emb_layers.0.weight"].T + S["all_emb_layers.0.bias"], 0.0)
    return h @ S["fcmu.weight"].T + S["fcmu.bias"]


def test_the_artifact_decodes_as_the_authors_network_at_their_times(imported):
    _, S, result = imported
    m = artifact.load(result.path)
    rng = np.random.default_rng(0)
    latents = np.array(PAPER_LATENTS + [(0.0, 0.0, 0.0)] + rng.normal(size=(8, 3)).tolist())
    poses = m.decode(latents, 64)  # waypoint i at u = i/63, i.e. the authors' t = i/64
    for z, got in zip(latents, poses):
        assert np.abs(got - numpy_decode(S, z, np.arange(64) / 64)).max() < 1e-6, z
    # any other waypoint count spans the same motion: u in [0, 1] is t in [0, 63/64]
    for z in latents[:3]:
        assert np.abs(m.decode(z[None], 17)[0] - numpy_decode(S, z, _unit_times(17) * 63 / 64)).max() < 1e-6


def test_the_encoder_reads_the_same_times_and_round_trips(imported):
    _, S, result = imported
    m = artifact.load(result.path)
    for z in PAPER_LATENTS + [(0.3, -0.4, 0.2)]:
        x = m.normaliser.forward(m.decode(np.array([z]), 64))  # (1, 64, 7) normalised
        mu = m.encode_normalised(x, _unit_times(64))[0]
        assert np.abs(mu - numpy_encode_mu(S, x[0], np.arange(64) / 64)).max() < 1e-5
    # decode -> encode -> decode gives the motion back (a VAE's encoder shrinks z a little, so not z itself)
    z = np.array(PAPER_LATENTS)
    poses = m.decode(z, 64)
    again = m.decode(m.trajectory_latents(m.normaliser.forward(poses), _unit_times(64)), 64)
    assert np.abs(again - poses)[..., :3].max() < 2e-3 and np.abs(again - poses)[..., 3:].max() < 0.1


def test_model_json_records_provenance_licence_conventions_and_the_prior(imported):
    ckpt, _, result = imported
    meta = json.loads((result.path / artifact.META).read_text())
    src = meta["provenance"]["source"]
    assert src["repository"] == "travers-rhodes/IROS2022CurvVAE" and src["commit"] == importers.AUTHORS_COMMIT
    assert src["path"] == importers.AUTHORS_PATH and src["branch"] == "banana_demo"
    assert src["sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest() == result.sha256
    assert meta["provenance"]["licence"] == {"name": "MIT", "copyright": "Copyright (c) 2022 Travers Rhodes",
                                             "file": "LICENSE.txt"}
    assert (result.path / "LICENSE.txt").read_bytes() == (SHIPPED / "LICENSE.txt").read_bytes()
    assert meta["provenance"]["conventions"]["time_input"]["scale"] == 63 / 64
    assert meta["latent_stats"]["source"] == "prior" and meta["latent_stats"]["mean"] == [0.0] * 3
    assert meta["latent_stats"]["cov"] == np.eye(3).tolist() and "min" not in meta["latent_stats"]
    assert meta["architecture"]["beta"] == meta["architecture"]["gamma"] == 1e-3
    assert artifact.latent_stats_source(meta) == "prior"
    assert artifact.source_line(meta) == "imported from travers-rhodes/IROS2022CurvVAE@f45f8f28d974 (MIT)"


def test_a_file_other_than_the_published_one_imports_with_a_warning(imported):
    _, _, result = imported  # made from the shipped artifact's float32 weights: not the published bytes
    assert result.matches_published is False and result.published_sha256 == importers.PUBLISHED[
        (importers.AUTHORS_COMMIT, importers.AUTHORS_PATH)]["sha256"]
    assert len(result.warnings) == 1 and "differs from the published" in result.warnings[0]


def test_a_file_with_nothing_published_for_it_imports_without_a_warning(imported, tmp_path):
    ckpt, _, _ = imported
    source = importers.Source(commit="0" * 40, path="elsewhere/model_state_dict.pt")
    result = importers.import_authors(ckpt, tmp_path / "other", source=source)
    assert result.matches_published is None and result.warnings == []
    assert json.loads((result.path / artifact.META).read_text())["provenance"]["source"]["commit"] == "0" * 40


def test_the_imported_artifact_is_readable_by_every_user_whatever_the_umask(imported, tmp_path):
    ckpt, _, _ = imported
    with private_umask():
        result = importers.import_authors(ckpt, tmp_path / "banana")
    assert modes(result.path) == published([artifact.META, artifact.WEIGHTS, "LICENSE.txt"])


def test_the_shipped_artifact_is_the_published_checkpoint_imported():
    meta = json.loads((SHIPPED / artifact.META).read_text())
    src = meta["provenance"]["source"]
    assert src["sha256"] == src["published_sha256"] == importers.PUBLISHED[(src["commit"], src["path"])]["sha256"]
    assert "tilt_latents" not in meta or meta["tilt_latents"]  # stored later, by latent-search --store
    artifact.load(SHIPPED)


class Foo:
    pass


def _with(**changes):
    def make():
        state = authors_state_dict()
        for k, v in changes.items():
            if v is None:
                del state[k]
            else:
                state[k] = v
        return state
    return make


def _nan():
    state = authors_state_dict()
    state["all_recon_layers.1.bias"][2] = float("nan")
    return state


BAD = {  # name -> (how to write the file, words the error must contain)
    "missing": (_with(**{"fcmu.bias": None}), ["missing tensor fcmu.bias", "float32 (3,)"]),
    "wrong_shape": (_with(**{"all_recon_layers.0.weight": torch.zeros(1000, 5)}),
                    ["tensor all_recon_layers.0.weight is float32 (1000, 5), expected float32 (1000, 4)"]),
    "float64": (_with(**{"fcmu.weight": torch.zeros(3, 1000, dtype=torch.float64)}),
                ["tensor fcmu.weight is float64 (3, 1000), expected float32 (3, 1000)"]),
    "extra": (_with(**{"all_recon_layers.2.weight": torch.zeros(7, 7)}),
              ["unexpected tensor(s) all_recon_layers.2.weight"]),
    "nan": (_nan, ["tensor all_recon_layers.1.bias contains NaN or inf"]),
    "non_tensor": (lambda: {**authors_state_dict(), "epoch": 12}, ["only tensors", "'epoch' is int"]),
    "not_a_dict": (lambda: [torch.zeros(3)], ["expected a state dict", "got list"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_state_dicts_are_refused_naming_the_tensor_and_nothing_is_written(tmp_path, case):
    make, words = BAD[case]
    ckpt = save_checkpoint(tmp_path / "src", make())
    with pytest.raises(CheckpointError) as e:
        importers.import_authors(ckpt, tmp_path / "out")
    for w in words:
        assert w in str(e.value), str(e.value)
    assert str(ckpt) in str(e.value) and not (tmp_path / "out").exists()


def _raw(content: bytes):
    return lambda folder: (folder / "model_state_dict.pt").write_bytes(content)


class _Sneaky:  # unpickling it would run code: the importer must refuse it unread
    def __reduce__(self):
        return (print, ("pwned",))


@pytest.mark.parametrize("content, words", [
    (pickle.dumps(Foo(), protocol=2), ["a Python pickle", "Unsupported global", "Foo", "nothing is unpickled"]),
    (pickle.dumps(_Sneaky()), ["a Python pickle", "not a weights-only torch checkpoint"]),
    (pickle.dumps({"fcmu.bias": [1.0, 2.0]}), ["a Python pickle", "not a weights-only torch checkpoint"]),
    (bytes(range(256)) * 4, ["not a torch checkpoint", "starts with b'\\x00\\x01"]),
    (b"hello, this is text\n", ["not a torch checkpoint", "starts with b'hello, t'"]),
    (b"", ["empty file"]),
], ids=["pickled_class", "pickled_reduce", "plain_pickle", "garbage", "text", "empty"])
def test_files_that_are_not_weights_only_checkpoints_are_refused_unread(tmp_path, capfd, content, words):
    src = tmp_path / "src"
    ckpt = save_checkpoint(src, {})
    ckpt.write_bytes(content)
    with pytest.raises(CheckpointError) as e:
        importers.import_authors(ckpt, tmp_path / "out")
    for w in words:
        assert w in str(e.value), str(e.value)
    assert "pwned" not in capfd.readouterr().out and not (tmp_path / "out").exists()


def test_a_truncated_checkpoint_and_a_torch_file_of_objects_are_refused(tmp_path):
    ckpt = save_checkpoint(tmp_path / "src", authors_state_dict())
    blob = ckpt.read_bytes()
    ckpt.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match="truncated or damaged"):
        importers.import_authors(ckpt, tmp_path / "out")
    torch.save({"model": Foo()}, ckpt)
    with pytest.raises(CheckpointError, match="holds more than tensors .*Unsupported global.*Foo"):
        importers.import_authors(ckpt, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_licence_is_required_and_must_look_like_one(tmp_path):
    ckpt = save_checkpoint(tmp_path / "src", authors_state_dict())
    (tmp_path / "src" / "LICENSE.txt").unlink()
    with pytest.raises(CheckpointError, match="no licence file next to the checkpoint"):
        importers.import_authors(ckpt, tmp_path / "out")
    (tmp_path / "notes.txt").write_text("just some notes\n")
    with pytest.raises(CheckpointError, match="not a licence text"):
        importers.import_authors(ckpt, tmp_path / "out", licence=tmp_path / "notes.txt")
    assert not (tmp_path / "out").exists()
