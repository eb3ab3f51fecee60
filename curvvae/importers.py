"""Models trained elsewhere, turned into ordinary artifacts: the paper authors' CurvVAE checkpoints.

`import_authors(checkpoint, out_dir)` reads a state dict saved by the authors' code
(travers-rhodes/IROS2022CurvVAE), checks every tensor, maps it onto `curvvae.models.vae.VAE`
and writes an artifact (`curvvae.artifact`) with the authors' normalisation, a provenance
block (repository, commit, file, sha256, licence) and the prior N(0, I) as its latent
statistics (the training latents are not published).

Two conventions differ between the authors' model and this project's, and both are settled
here so that every consumer of the artifact (torch, the fused C decoder, the model server's
fast path) needs no special case:

  * input order: the authors feed (x, t) to the encoder and (z, t) to the decoder, time last,
    as `VAE` does;
  * time: the authors' sample i of 64 has t = i / 64 (0 .. 63/64); the project's trajectory
    models take u = i / (n - 1) on [0, 1]. t = u * 63/64, so the factor 63/64 is folded into
    the time column of both first layers (computed in float64, stored float32).

Never unpickles anything: the checkpoint is read with `torch.load(weights_only=True)` (the
authors' `model_args.p` pickle is never read), and nothing is written unless every check passed.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import os
import pickle
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from curvvae import __version__, artifact
from curvvae.data.demos import FORK_POSE_KINDS, FORK_POSE_NAMES, Normaliser
from curvvae.model import LatentModel
from curvvae.models.vae import VAE, VAEConfig


class CheckpointError(ValueError):
    """A checkpoint that cannot be imported; the message names the file and the problem."""


# --- the authors' published banana model (docs/reproduction.md, section 1) -------------------------

AUTHORS_REPOSITORY = "travers-rhodes/IROS2022CurvVAE"
AUTHORS_BRANCH = "banana_demo"
AUTHORS_COMMIT = "f45f8f28d9748649242051e9b8bba3e00a0648c8"
AUTHORS_PATH = "notebooks/trainedmodels/banana_lat3_curvreg0.001_beta0.001_20221208-151826/model_state_dict.pt"

# (commit, path in the repository) -> what is published about that file
PUBLISHED = {
    (AUTHORS_COMMIT, AUTHORS_PATH): {
        "sha256": "1aab6819e97ba7bdb8946a847cf999dfd31b9a16c9f2a36c26acbc4711ce9f93",
        "trained": "2022-12-08",
        "data": "155 cleaned banana pick-up attempts of 'A Dataset of Food Manipulation Strategies' (real human "
                "fork demonstrations)",
    },
}

# The authors' layout: input_dim 7 (+1 time), latent_dim 3, one hidden layer of 1000 ReLUs,
# trained with beta = gamma = 1e-3 (the model folder's name and model_args.p).
AUTHORS_DATA_DIM, AUTHORS_LATENT_DIM, AUTHORS_HIDDEN = 7, 3, 1000
BETA = GAMMA = 1e-3
AUTHORS_N_TIMES = 64  # sample i of 64 has t = i / 64
TIME_SCALE = (AUTHORS_N_TIMES - 1) / AUTHORS_N_TIMES  # t = u * 63/64 for the project's u = i / 63

# x_norm = (x - mean) * scale, from the authors' notebooks' recorded outputs
AUTHORS_MEAN = (0.00227658, -0.00117697, 0.01217820, -0.04935249, 0.37343377, -0.89429268, -0.01921521)
AUTHORS_POSITION_SCALE = 5.599384363139225
AUTHORS_QUATERNION_SCALE = 0.895901498102276  # = 0.16 * 5.599...
AUTHORS_QUAT_RATIO = 0.16

# name -> shape, in the order of the authors' state dict description
AUTHORS_TENSORS = {
    "all_emb_layers.0.weight": (AUTHORS_HIDDEN, AUTHORS_DATA_DIM + 1),
    "all_emb_layers.0.bias": (AUTHORS_HIDDEN,),
    "fcmu.weight": (AUTHORS_LATENT_DIM, AUTHORS_HIDDEN), "fcmu.bias": (AUTHORS_LATENT_DIM,),
    "fclogvar.weight": (AUTHORS_LATENT_DIM, AUTHORS_HIDDEN), "fclogvar.bias": (AUTHORS_LATENT_DIM,),
    "all_recon_layers.0.weight": (AUTHORS_HIDDEN, AUTHORS_LATENT_DIM + 1),
    "all_recon_layers.0.bias": (AUTHORS_HIDDEN,),
    "all_recon_layers.1.weight": (AUTHORS_DATA_DIM, AUTHORS_HIDDEN), "all_recon_layers.1.bias": (AUTHORS_DATA_DIM,),
}


def authors_normaliser() -> Normaliser:
    scale = [AUTHORS_POSITION_SCALE] * 3 + [AUTHORS_QUATERNION_SCALE] * 4
    return Normaliser(mean=np.array(AUTHORS_MEAN, dtype=np.float64), scale=np.array(scale, dtype=np.float64),
                      quat_ratio=AUTHORS_QUAT_RATIO)


# --- reading ------------------------------------------------------------------------------------------


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], str]:
    """(the authors' tensors, checked, on the CPU; the sha256 of the file's bytes)."""
    path = Path(path)
    try:
        blob = path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read ({e.strerror or e})") from None
    digest = hashlib.sha256(blob).hexdigest()
    if not blob:
        raise CheckpointError(f"{path}: empty file, not a torch checkpoint")
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols on its way to refusing a file
            warnings.simplefilter("ignore")
            state = torch.load(io.BytesIO(blob), weights_only=True, map_location="cpu")
    except Exception as e:  # untrusted bytes: whatever the safe loader raises means "not a checkpoint"
        raise CheckpointError(f"{path}: {_why_unreadable(blob, e)}; only weights-only torch checkpoints (a state dict "
                           "of tensors) are imported, nothing is unpickled") from None
    return check_tensors(state, path), digest


def _why_unreadable(blob: bytes, e: Exception) -> str:
    reason = _loader_reason(e)
    if blob[:4] == b"PK\x03\x04":
        if not zipfile.is_zipfile(io.BytesIO(blob)):
            return "a truncated or damaged torch checkpoint (its zip archive cannot be read)"
        return f"a torch checkpoint that holds more than tensors ({reason})"
    if blob[:1] == b"\x80":  # the pickle PROTO opcode: a plain pickle (or torch's legacy format)
        refused = f": {reason}" if "global" in reason.lower() else ""
        return f"a Python pickle (protocol {blob[1]}), not a weights-only torch checkpoint{refused}"
    return f"not a torch checkpoint (torch.save writes a zip archive; this file starts with {blob[:8]!r})"


def _loader_reason(e: Exception) -> str:
    """The useful part of torch's refusal (its message is a page of advice about trusting the file)."""
    text = str(e)
    if isinstance(e, pickle.UnpicklingError) and "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].strip()
        for advice in (". Please use", " Check the documentation"):  # torch's advice, not the reason
            text = text.split(advice, 1)[0]
    text = " ".join(text.split())
    return f"{type(e).__name__}: {text[:300]}" if text else type(e).__name__


def check_tensors(state, where: str | os.PathLike = "checkpoint") -> dict[str, torch.Tensor]:
    """The authors' tensors by name, each float32, of its shape and finite; otherwise an error naming them all."""
    if not isinstance(state, dict):
        raise CheckpointError(f"{where}: expected a state dict (tensor name -> tensor), got {type(state).__name__}")
    problems = []
    not_tensors = [f"{k!r} is {type(v).__name__}" for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if not_tensors:
        raise CheckpointError(f"{where}: a state dict holds only tensors, but entry {', '.join(not_tensors)}")
    for name, shape in AUTHORS_TENSORS.items():
        if name not in state:
            problems.append(f"missing tensor {name} (expected float32 {shape})")
            continue
        t = state[name]
        if tuple(t.shape) != shape or t.dtype != torch.float32:
            problems.append(f"tensor {name} is {_dtype(t.dtype)} {tuple(t.shape)}, expected float32 {shape}")
        elif not torch.isfinite(t).all():
            problems.append(f"tensor {name} contains NaN or inf")
    extra = sorted(set(state) - set(AUTHORS_TENSORS))
    if extra:
        problems.append(f"unexpected tensor(s) {', '.join(extra)}")
    if problems:
        raise CheckpointError(f"{where}: not the authors' CurvVAE layout (data 7, latent 3, hidden 1000): "
                           + "; ".join(problems))
    return {k: state[k].detach().to("cpu") for k in AUTHORS_TENSORS}


def _dtype(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


# --- mapping ------------------------------------------------------------------------------------------


def to_vae(tensors: dict[str, torch.Tensor]) -> VAE:
    """The authors' tensors as this project's VAE, the time column scaled for u in [0, 1] (see the module doc)."""
    def time_scaled(weight: torch.Tensor, column: int) -> torch.Tensor:
        w = weight.to(torch.float64).clone()
        w[:, column] *= TIME_SCALE  # float64, then one rounding to float32
        return w.to(torch.float32)

    cfg = VAEConfig(data_dim=AUTHORS_DATA_DIM, latent_dim=AUTHORS_LATENT_DIM, hidden=(AUTHORS_HIDDEN,), time_input=True,
                    beta=BETA, gamma=GAMMA)
    net = VAE(cfg)
    net.load_state_dict({
        "encoder.0.weight": time_scaled(tensors["all_emb_layers.0.weight"], AUTHORS_DATA_DIM),  # input (x, t)
        "encoder.0.bias": tensors["all_emb_layers.0.bias"],
        "encoder.2.weight": torch.cat([tensors["fcmu.weight"], tensors["fclogvar.weight"]]),  # rows: mu, logvar
        "encoder.2.bias": torch.cat([tensors["fcmu.bias"], tensors["fclogvar.bias"]]),
        "decoder.0.weight": time_scaled(tensors["all_recon_layers.0.weight"], AUTHORS_LATENT_DIM),  # input (z, t)
        "decoder.0.bias": tensors["all_recon_layers.0.bias"],
        "decoder.2.weight": tensors["all_recon_layers.1.weight"],
        "decoder.2.bias": tensors["all_recon_layers.1.bias"],
    })
    net.eval()
    return net


def prior_latent_stats(latent_dim: int) -> dict:
    """latent_stats for a model whose training latents are unknown: the VAE prior N(0, I), no range."""
    eye = np.eye(latent_dim)
    return {"source": "prior", "mean": [0.0] * latent_dim, "std": [1.0] * latent_dim, "cov": eye.tolist(),
            "note": "the training latents are not published: the VAE prior N(0, I) stands for them"}


# --- import -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Source:
    """Where the checkpoint comes from, as recorded in model.json."""

    repository: str = AUTHORS_REPOSITORY
    branch: str = AUTHORS_BRANCH
    commit: str = AUTHORS_COMMIT
    path: str = AUTHORS_PATH

    @property
    def published(self) -> dict | None:
        return PUBLISHED.get((self.commit, self.path))


@dataclass
class ImportResult:
    path: Path
    sha256: str
    published_sha256: str | None  # None: nothing is published for this commit and file
    warnings: list[str] = field(default_factory=list)

    @property
    def matches_published(self) -> bool | None:
        return None if self.published_sha256 is None else self.sha256 == self.published_sha256


def read_licence(path: str | os.PathLike) -> tuple[dict, bytes]:
    """(licence record, the file's bytes) from a LICENSE.txt: its first line names it, a 'Copyright' line."""
    path = Path(path)
    try:
        raw = path.read_bytes()
        text = raw.decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: cannot read the licence ({e})") from None
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    copyright_ = next((line for line in lines if line.lower().startswith("copyright")), None)
    if not lines or copyright_ is None:
        raise CheckpointError(f"{path}: not a licence text (no title line or no 'Copyright' line)")
    title = lines[0]
    name = title.removesuffix(" License").removesuffix(" LICENSE") if title.lower().endswith(" license") else title
    return {"name": name, "copyright": copyright_, "file": "LICENSE.txt"}, raw


def import_authors(checkpoint: str | os.PathLike, out_dir: str | os.PathLike, *, source: Source = Source(),
                   licence: str | os.PathLike | None = None) -> ImportResult:
    """Check and convert an authors' CurvVAE checkpoint into an artifact at out_dir (with its LICENSE.txt).

    licence: the source repository's licence text (default: LICENSE.txt next to the checkpoint);
    it is required, since the MIT licence asks that its notice travel with every copy.
    """
    checkpoint = Path(checkpoint)
    licence_path = Path(licence) if licence is not None else checkpoint.parent / "LICENSE.txt"
    if licence is None and not licence_path.is_file():
        raise CheckpointError(f"{licence_path}: no licence file next to the checkpoint; pass the source repository's "
                           "licence text (it is copied into the artifact)")
    licence_record, licence_bytes = read_licence(licence_path)
    tensors, digest = read_checkpoint(checkpoint)
    published = source.published
    notes = []
    if published is not None and digest != published["sha256"]:
        notes.append(f"{checkpoint}: sha256 {digest} differs from the published {published['sha256']} of "
                        f"{source.repository}@{source.commit[:12]}:{source.path}; imported with its own sha256")
    model = LatentModel(family="curvvae", net=to_vae(tensors), normaliser=authors_normaliser(),
                        names=FORK_POSE_NAMES, kinds=FORK_POSE_KINDS)
    same = published is not None and digest == published["sha256"]
    meta = {
        "provenance": {
            "kind": "imported",
            "source": {"repository": source.repository, "url": f"https://github.com/{source.repository}",
                       "branch": source.branch, "commit": source.commit, "path": source.path,
                       "sha256": digest, "published_sha256": None if published is None else published["sha256"],
                       "checkpoint_file": checkpoint.name},
            "licence": licence_record,
            "imported": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "importer": f"curvvae {__version__} (curvvae import authors)",
            "conventions": {
                "time_input": {"scale": TIME_SCALE, "why": (
                    "the authors' sample i of 64 has t = i/64 (0 .. 63/64); this project's trajectory models take "
                    "u = i/(n-1) on [0, 1]; t = u * 63/64 is folded into the time column of encoder.0.weight and "
                    "decoder.0.weight (float64, stored float32), so the artifact decodes like any other")},
                "input_order": "encoder (x[7], t), decoder (z[3], t): as the authors'",
                "tensors": {"encoder.0": "all_emb_layers.0", "encoder.2": "rows [fcmu; fclogvar]",
                            "decoder.0": "all_recon_layers.0", "decoder.2": "all_recon_layers.1"},
                "normalisation": "the authors' mean and scale (positions 5.599384363139225, quaternion "
                                 "components 0.895901498102276)",
            },
        },
        "training": {"by": source.repository, "beta": BETA, "gamma": GAMMA, "latent_dim": AUTHORS_LATENT_DIM,
                     "hidden": [AUTHORS_HIDDEN], "trained": published["trained"] if same else None,
                     **({} if same else {"note": "settings of the published checkpoint's layout, assumed"})},
        "data": {"description": published["data"] if same else None, "n_times": AUTHORS_N_TIMES,
                 "n_demonstrations": 155 if same else None},
        "latent_stats": prior_latent_stats(AUTHORS_LATENT_DIM),
    }
    path = artifact.save(model, out_dir, meta, extra_files={"LICENSE.txt": licence_bytes})
    return ImportResult(path=path, sha256=digest, published_sha256=None if published is None else published["sha256"],
                        warnings=notes)
