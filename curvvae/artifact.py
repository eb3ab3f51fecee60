"""Self-describing model artifacts: a folder with weights, metadata and a loss-curve plot.

    ARTIFACT/
      model.safetensors   weights (safetensors: plain tensors, never executable code)
      model.json          format, family, architecture, normalisation, training config,
                          data fingerprint and split, metrics, latent statistics, loss curve,
                          and the sha256 of model.safetensors
      loss_curve.png      the training loss terms
      (other files)       e.g. LICENSE.txt of an imported model (`save(..., extra_files=...)`)

Loading checks everything before building a model: the format tag, the
weights' checksum (a truncated or corrupted file fails here), every tensor's
name, shape, dtype and finiteness against the architecture. Any failure is an
`ArtifactError` naming the file and the problem (`UnreadableArtifact` when this
user may not read it). Saving writes a sibling temp folder and renames it into
place, so a reader never sees a half-written artifact and a failed save leaves
the old one untouched.

An artifact is read by another user than the one who wrote it (the model
server runs as its own service account), so every write leaves it readable by
all whatever the writer's umask: the folder FOLDER_MODE (0755), each file
FILE_MODE (0644). The temp folder (mkdtemp: 0700) and the safetensors writer
(0600) would otherwise make it owner-only.

After training, an artifact may gain metadata that is computed from the
finished model, e.g. the latents found for target start tilts
(`curvvae latent-search --store`). Only the keys in `EXTRA_META` can be added
this way (`update_meta`), each with its own check that `load` also runs; the
weights are never rewritten, so their checksum stays valid.

A trained VAE's "training" metadata records how to train it again: its TrainConfig (with
"deterministic": the same weights bit for bit on every CPU and core count) and "kernel_variant" and
"threads", the fused kernels' build and the thread count it was trained with (`trained_with`; an
artifact written before they were recorded has neither, and loads).

`latent_stats` says where a model's latents are expected to lie: "source"
"training" (the embeddings of its training demonstrations, as `curvvae.fit`
writes them; an artifact without the field is read as "training") or "prior"
(N(0, I), for an imported model whose training latents are not published).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save_file

from curvvae import __version__
from curvvae.data.demos import DataError, Normaliser
from curvvae.model import FAMILIES, LatentModel
from curvvae.models.pca import PCA, PCAConfig
from curvvae.models.vae import VAE, VAEConfig
# where latent_stats come from: the model's own training latents, or the VAE prior N(0, I); one vocabulary
# on disk and on the wire
from curvvae_proto.messages import LATENT_STATS_SOURCES

FORMAT = "curvvae.artifact/1"
WEIGHTS = "model.safetensors"
META = "model.json"
CURVE_PNG = "loss_curve.png"
FOLDER_MODE = 0o755  # every artifact folder and file, whatever the umask (module docstring)
FILE_MODE = 0o644


class ArtifactError(ValueError):
    """An artifact that cannot be loaded or written; the message names the file and the problem."""


class UnreadableArtifact(ArtifactError):
    """An artifact file or folder this user may not read (its permissions); `path` is what was refused."""

    def __init__(self, path: str | os.PathLike, error: OSError):
        self.path = Path(path)
        super().__init__(f"{self.path}: this user may not read it ({error.strerror or error})")


def _read(path: Path) -> bytes:
    """A file's bytes; a failure to read it is an ArtifactError naming the file."""
    try:
        return path.read_bytes()
    except PermissionError as e:
        raise UnreadableArtifact(path, e) from None
    except OSError as e:
        raise ArtifactError(f"{path}: cannot read ({e.strerror or e})") from None


def _check_tilt_latents(value, meta: dict) -> None:
    """{"30": [z1, z2, z3], ...}: canonical tilt keys (degrees in [0, 180]) -> latent_dim finite numbers."""
    latent_dim = meta["architecture"]["latent_dim"]
    if not isinstance(value, dict):
        raise ValueError(f"expected a table of tilt (degrees) -> latent, got {type(value).__name__}")
    for key, z in value.items():
        try:
            tilt = float(key)
        except ValueError:
            tilt = float("nan")
        if not (0.0 <= tilt <= 180.0) or key != format(tilt, "g"):
            raise ValueError(f"key {key!r}: expected a tilt in degrees written like '30' or '22.5', in [0, 180]")
        if (not isinstance(z, list) or len(z) != latent_dim
                or not all(type(v) in (int, float) and np.isfinite(v) for v in z)):
            raise ValueError(f"tilt {key}: expected a list of {latent_dim} finite numbers, got {z!r}")


def _check_json_table(value, meta: dict) -> None:
    if not isinstance(value, dict):
        raise ValueError(f"expected a JSON object, got {type(value).__name__}")


# key -> check(value, full metadata): the metadata an artifact may gain after training (update_meta)
EXTRA_META = {
    "tilt_latents": _check_tilt_latents,  # target start tilt -> latent (curvvae.latent_search)
    "tilt_latent_search": _check_json_table,  # how they were found and what they achieve
}


def latent_stats_source(meta: dict) -> str:
    """"training" or "prior": what the artifact's latent_stats describe (no field: "training")."""
    stats = meta.get("latent_stats")
    return stats.get("source", "training") if isinstance(stats, dict) else "training"


def source_line(meta: dict) -> str:
    """One short line saying where a model comes from (the model list shows it)."""
    imported = (meta.get("provenance") or {}).get("source")
    if imported:
        licence = (meta["provenance"].get("licence") or {}).get("name")
        return (f"imported from {imported.get('repository')}@{str(imported.get('commit'))[:12]}"
                + (f" ({licence})" if licence else ""))
    data = meta.get("data") or {}
    n = data.get("n_demonstrations")
    return f"trained on {n if n is not None else 'unknown'} demonstrations" + (
        f" ({data['source']})" if data.get("source") else "")


def trained_with(meta: dict) -> dict:
    """{"deterministic": bool, "kernel_variant": str | None, "threads": int | None}: how the model was trained,
    None (and False) where the artifact does not say (a PCA, an imported model, an older artifact)."""
    training = meta.get("training") if isinstance(meta.get("training"), dict) else {}
    return {"deterministic": training.get("deterministic", False), "kernel_variant": training.get("kernel_variant"),
            "threads": training.get("threads")}


def _check_trained_with(meta: dict, where: Path) -> None:
    ran = trained_with(meta)
    if not isinstance(ran["deterministic"], bool):
        raise ArtifactError(f"{where}: training.deterministic is {ran['deterministic']!r}, expected true or false")
    if ran["kernel_variant"] is not None and not (isinstance(ran["kernel_variant"], str) and ran["kernel_variant"]):
        raise ArtifactError(f"{where}: training.kernel_variant is {ran['kernel_variant']!r}, expected a build's name")
    threads = ran["threads"]
    if threads is not None and not (type(threads) is int and threads >= 1):
        raise ArtifactError(f"{where}: training.threads is {threads!r}, expected a whole number >= 1")


def _check_extra(meta: dict, where: Path) -> None:
    for key, check in EXTRA_META.items():
        if key in meta:
            try:
                check(meta[key], meta)
            except (ValueError, TypeError, KeyError) as e:
                raise ArtifactError(f"{where}: bad {key} ({e})") from None


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _tensors(model: LatentModel) -> dict[str, torch.Tensor]:
    if model.family == "pca":
        return {k: torch.as_tensor(v, dtype=torch.float64).contiguous() for k, v in model.net.state().items()}
    return {k: v.detach().to(torch.float32).contiguous() for k, v in model.net.state_dict().items()}


def _expected(family: str, config) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    if family == "pca":
        return {k: (tuple(v.shape), torch.float64) for k, v in
                PCA(config, np.zeros(config.vector_dim), np.zeros((config.latent_dim, config.vector_dim)),
                    np.ones(config.latent_dim)).state().items()}
    return {k: (tuple(v.shape), torch.float32) for k, v in VAE(config).state_dict().items()}


def save(model: LatentModel, out_dir: str | os.PathLike, meta: dict, curve: dict | None = None,
         extra_files: dict[str, bytes] | None = None) -> Path:
    """Write model + metadata (+ loss curve, + `extra_files` name -> bytes) as an artifact folder; returns its path."""
    out = Path(out_dir)
    extra_files = dict(extra_files or {})
    for name in extra_files:
        if name in (WEIGHTS, META, CURVE_PNG) or Path(name).name != name or name.startswith("."):
            raise ArtifactError(f"{out}: extra file name {name!r} is not a plain new file name")
    if out.exists() and not (out.is_dir() and (not any(out.iterdir()) or (out / META).exists())):
        raise ArtifactError(f"{out}: exists and is not an artifact folder; refusing to overwrite it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        save_file(_tensors(model), str(tmp / WEIGHTS), metadata={"format": FORMAT, "family": model.family})
        full = {
            "format": FORMAT,
            "library_version": __version__,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "family": model.family,
            "setting": "trajectory" if model.is_trajectory_model else "pose",
            "architecture": model.config.to_dict(),
            "normalisation": model.normaliser.to_dict(),
            "pose_names": list(model.names),
            "pose_kinds": list(model.kinds),
            **meta,
            "loss_curve": curve or {},
            "weights_sha256": _sha256(tmp / WEIGHTS),
        }
        (tmp / META).write_text(json.dumps(full, indent=1, allow_nan=False))
        if curve and curve.get("batch"):
            plot_loss_curve(curve, tmp / CURVE_PNG, title=f"{model.family} training")
        for name, content in extra_files.items():
            (tmp / name).write_bytes(content)
        for f in tmp.iterdir():  # readable by the model server's user too (module docstring)
            os.chmod(f, FILE_MODE)
        os.chmod(tmp, FOLDER_MODE)
        # Swap into place: old -> backup, new -> out, drop backup.
        backup = None
        if out.exists():
            backup = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, backup)
        os.replace(tmp, out)
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def load(path: str | os.PathLike) -> LatentModel:
    """Load and fully check an artifact folder (or its model.json)."""
    path = Path(path)
    root = path.parent if path.name == META else path
    meta_path, weights_path = root / META, root / WEIGHTS
    try:  # looking at a file needs the right to enter its folder: without it, this fails here
        if not root.is_dir():
            raise ArtifactError(f"{root}: no such artifact folder")
        for p in (meta_path, weights_path):
            if not p.is_file():
                raise ArtifactError(f"{p}: missing (an artifact needs {META} and {WEIGHTS})")
    except PermissionError as e:
        raise UnreadableArtifact(e.filename or root, e) from None
    try:
        meta = json.loads(_read(meta_path).decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{meta_path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ArtifactError(f"{meta_path}: format {found!r}, expected {FORMAT!r} (not a curvvae artifact?)")
    family = meta.get("family")
    if family not in FAMILIES:
        raise ArtifactError(f"{meta_path}: unknown family {family!r}; expected one of {FAMILIES}")
    # Read the weights once into memory: the checksum and the tensors then come from the same bytes,
    # and no tensor is a memory map of a file that a later write could truncate under a running server.
    blob = _read(weights_path)
    digest = hashlib.sha256(blob).hexdigest()
    if digest != meta.get("weights_sha256"):
        raise ArtifactError(f"{weights_path}: checksum {digest[:12]}… does not match the metadata's "
                            f"{str(meta.get('weights_sha256'))[:12]}… (truncated, corrupted or replaced file)")
    try:
        config = (PCAConfig if family == "pca" else VAEConfig).from_dict(dict(meta["architecture"]))
        normaliser = Normaliser.from_dict(meta["normalisation"])
        names, kinds = tuple(meta["pose_names"]), tuple(meta["pose_kinds"])
    except (KeyError, TypeError, ValueError, DataError) as e:
        raise ArtifactError(f"{meta_path}: bad metadata ({type(e).__name__}: {e})") from None
    if normaliser.mean.shape != (config.data_dim,) or len(names) != config.data_dim or len(kinds) != config.data_dim:
        raise ArtifactError(f"{meta_path}: normalisation/pose layout does not match data_dim {config.data_dim}")
    _check_extra(meta, meta_path)
    _check_trained_with(meta, meta_path)
    if latent_stats_source(meta) not in LATENT_STATS_SOURCES:
        raise ArtifactError(f"{meta_path}: latent_stats source {latent_stats_source(meta)!r}, expected one of "
                            f"{LATENT_STATS_SOURCES}")
    try:
        tensors = load_safetensors(blob)
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise ArtifactError(f"{weights_path}: not a readable safetensors file ({e})") from None
    expected = _expected(family, config)
    if set(tensors) != set(expected):
        raise ArtifactError(f"{weights_path}: tensors {sorted(tensors)} do not match the architecture's "
                            f"{sorted(expected)}")
    for name, (shape, dtype) in expected.items():
        t = tensors[name]
        if tuple(t.shape) != shape or t.dtype != dtype:
            raise ArtifactError(f"{weights_path}: tensor {name} is {t.dtype} {tuple(t.shape)}, expected {dtype} {shape}")
        if not torch.isfinite(t).all():
            raise ArtifactError(f"{weights_path}: tensor {name} contains NaN or inf")
    if family == "pca":
        net = PCA(config, *(tensors[k].numpy() for k in ("mean", "components", "scales")))
    else:
        net = VAE(config)
        net.load_state_dict(tensors)
        net.eval()
    return LatentModel(family=family, net=net, normaliser=normaliser, names=names, kinds=kinds, meta=meta)


def update_meta(path: str | os.PathLike, updates: dict) -> dict:
    """Add or replace post-training metadata (the keys of EXTRA_META) in an artifact; returns the new metadata.

    The artifact is loaded and fully checked first, and the new model.json is checked before it
    replaces the old one (temp file + rename in the same folder: a reader sees the old or the new file,
    never half of one; FILE_MODE, as save writes it). The weights are not touched, so weights_sha256
    stays valid.
    """
    root = Path(path)
    root = root.parent if root.name == META else root
    load(root)  # refuses a damaged or foreign artifact before anything is written
    unknown = sorted(set(updates) - set(EXTRA_META))
    if unknown:
        raise ArtifactError(f"{root / META}: {', '.join(map(repr, unknown))} cannot be changed after training "
                            f"(only {', '.join(EXTRA_META)} can)")
    meta = json.loads((root / META).read_text())
    meta.update(updates)
    try:
        text = json.dumps(meta, indent=1, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ArtifactError(f"{root / META}: the new metadata is not plain JSON ({e})") from None
    _check_extra(json.loads(text), root / META)
    tmp = root / f".{META}.tmp-{os.getpid()}"
    try:
        with open(tmp, "w") as f:
            os.fchmod(f.fileno(), FILE_MODE)
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, root / META)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return json.loads(text)


def plot_loss_curve(curve: dict, path: Path, title: str = "training") -> None:
    """Loss terms against batch, log scale, one panel per term."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    terms = [k for k in ("total", "recon", "kl", "curvature") if any(v > 0 for v in curve.get(k, []))]
    fig, axes = plt.subplots(1, len(terms), figsize=(3.2 * len(terms), 2.8), squeeze=False)
    for ax, k in zip(axes[0], terms):
        ax.plot(curve["batch"], curve[k], lw=1.2)
        ax.set_yscale("log")
        ax.set_title(k)
        ax.set_xlabel("batch")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
