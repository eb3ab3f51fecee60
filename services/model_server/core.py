"""The model server's logic, with no Zenoh in it: artifacts in, trajectories out.

  ModelStore       every artifact folder in a models directory, loaded and
                   checked; `reload()` picks up changed, new and removed
                   artifacts and swaps the whole set atomically, keeping the
                   old model when a new file is broken or unreadable
  ModelService     answers trajectory / latent-search / info / list requests
                   against a store, raising `RequestError` (code + message) for
                   bad requests

Out-of-distribution flags, per model, from its `latent_stats` (curvvae.artifact):

  "training"  the model's own training latents: `latent_outside_training_distribution` when the
              Mahalanobis distance to their Gaussian exceeds `ood_mahalanobis` (5),
              `latent_outside_training_range` outside their per-latent min/max;
  "prior"     an imported model whose training latents are not published: the distance is to
              the prior N(0, I), `latent_outside_prior_distribution` beyond `ood_prior_mahalanobis`
              (5: keeps all but ~1.5e-5 of the prior's mass and the paper's latents, |z| <= 4.6);
              no range flag (there is no training range).

An artifact, or the models directory, that the server's user may not read
(another user's 0700 / 0600 files) is a broken artifact like any other: it is
reported with what to do about it (`ReloadReport`), retried once it changes
(its permissions included), and the other models keep serving.

Never raises anything but RequestError for a request, and never lets a bad
request or a broken or unreadable artifact take the served models down.
"""

from __future__ import annotations

import functools
import logging
import os
import pwd
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from curvvae import artifact
from curvvae.artifact import ArtifactError, UnreadableArtifact
from curvvae.latent_search import (OOD_MAHALANOBIS, OOD_PRIOR_MAHALANOBIS, LatentSearchError, SearchConfig,
                                   SearchResult, search_tilts)
from curvvae.model import LatentModel
from curvvae.models import fused
from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import (MAX_LATENTS, FLAG_OUTSIDE_DISTRIBUTION, FLAG_OUTSIDE_PRIOR, FLAG_OUTSIDE_RANGE,
                                    DEFAULT_MODEL, LatentSearchReply, LatentSearchRequest, ModelInfo, ModelList,
                                    TrajectoryReply, TrajectoryRequest)


log = logging.getLogger(__name__)


class RequestError(Exception):
    """A request the server refuses; `code` is machine-readable, the message says what was wrong."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True)
class Served:
    """One loaded artifact and what is precomputed for answering queries about it."""

    name: str
    path: Path
    model: LatentModel
    signature: tuple  # _signature: changes when a file is replaced or its permissions change
    latent_mean: np.ndarray
    latent_prec: np.ndarray  # (pseudo-)inverse covariance of the training latents, (L, L)
    latent_min: np.ndarray  # -inf where there is no training range (prior statistics)
    latent_max: np.ndarray
    latent_source: str = "training"  # what latent_stats describe: "training" or "prior" (module docstring)
    screen_stats: np.ndarray = field(default=None, repr=False)  # the four above packed for fused.latent_screen
    # a trajectory model's LatentModel.trusted_decoder (None for a pose model): the codec checked the latents
    decode: object = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.screen_stats is None:
            object.__setattr__(self, "screen_stats", fused.latent_screen_stats(
                self.latent_mean, self.latent_prec, self.latent_min, self.latent_max))
        if self.decode is None and self.model.is_trajectory_model:
            object.__setattr__(self, "decode", self.model.trusted_decoder())

    @property
    def far_flag(self) -> str:
        """The flag of a latent beyond the distance limit: it names the distribution it was measured to."""
        return FLAG_OUTSIDE_PRIOR if self.latent_source == "prior" else FLAG_OUTSIDE_DISTRIBUTION

    @classmethod
    def load(cls, name: str, path: Path) -> "Served":
        signature = _signature(path)
        model = artifact.load(path)
        stats = model.meta.get("latent_stats", {})
        source = artifact.latent_stats_source(model.meta)
        L = model.latent_dim
        mean = np.asarray(stats.get("mean", [0.0] * L), dtype=np.float64)
        cov = np.asarray(stats.get("cov", np.eye(L).tolist()), dtype=np.float64).reshape(L, L)
        # pinv: a degenerate covariance (e.g. a latent that never varied) still gives finite distances
        prec = np.linalg.pinv(cov) if L else np.zeros((0, 0))
        ranged = source == "training"  # the prior has no range: its bounds never flag
        lo = np.asarray(stats.get("min", [-np.inf] * L) if ranged else [-np.inf] * L, dtype=np.float64)
        hi = np.asarray(stats.get("max", [np.inf] * L) if ranged else [np.inf] * L, dtype=np.float64)
        served = cls(name, path, model, signature, mean, prec, lo, hi, source)
        if served.decode is not None:
            served.decode(mean[None, :], 2)  # once now, so the first real query is as fast as the rest
        return served


def _signature(path: Path) -> tuple:
    """What changes when the artifact is replaced or its permissions change, so that one which failed for its
    permissions is tried again once they are fixed: the folder's mode and owner (not its times, which every
    temp file of `artifact.update_meta` moves), model.json's and the weights' (mtime_ns, ctime_ns, size)
    (ctime: chmod, chown and ACLs too); the errno of any that cannot be looked at."""
    out = []
    for p in (path, path / artifact.META, path / artifact.WEIGHTS):
        try:
            st = os.stat(p)
        except OSError as e:
            out.append(e.errno)
            continue
        out += [st.st_mode, st.st_uid, st.st_gid] if p == path else [st.st_mtime_ns, st.st_ctime_ns, st.st_size]
    return tuple(out)


def _unreadable(what: Path, folder: Path, recursive: bool) -> str:
    """What a permission error means for the server, and the commands that fix it."""
    uid = os.geteuid()  # the user the permissions are checked against
    try:
        owner = pwd.getpwuid(uid).pw_name
    except KeyError:  # a uid without an account (e.g. systemd's DynamicUser)
        owner = str(uid)
    r = "-R " if recursive else ""
    return (f"{what}: permission denied for the model server's user {owner} (uid {uid}); make it readable by "
            f"that user: `chmod {r}a+rX {folder}` (or `chown {r}{owner} {folder}`)")


def _load_problem(path: Path, e: Exception) -> str:
    """The message of a failed artifact load; a permission problem says how to make the artifact readable."""
    if isinstance(e, UnreadableArtifact):
        return _unreadable(e.path, path, recursive=True)
    return str(e)


@dataclass
class ReloadReport:
    loaded: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # name -> error message (old model kept if any)
    # the models directory could not be listed (its models kept serving); said once until the problem changes
    models_dir_problem: str = ""


class ModelStore:
    """The served models: name (the artifact folder's name) -> Served."""

    def __init__(self, models_dir: str | os.PathLike):
        self.models_dir = Path(models_dir)
        self._models: dict[str, Served] = {}
        self._failed: dict[str, tuple] = {}  # name -> signature that failed: not retried until it changes
        self._dir_problem = ""  # the last models_dir_problem reported

    @property
    def models(self) -> dict[str, Served]:
        return self._models  # replaced whole on reload, so a reader always sees one consistent set

    def _candidates(self) -> dict[str, Path]:
        """The artifact folders: those holding model.json, and those this user may not look into (reported as
        unreadable rather than passed over in silence). OSError when the models directory cannot be listed."""
        if not self.models_dir.is_dir():
            return {}
        found = {}
        for p in sorted(self.models_dir.iterdir()):
            if p.name.startswith("."):  # artifact.save's temporaries and backups: never serve them
                continue
            try:
                if p.is_dir() and (p / artifact.META).exists():
                    found[p.name] = p
            except PermissionError:
                found[p.name] = p
        return found

    def reload(self) -> ReloadReport:
        """Load what is new or changed; keep the old model for any artifact that fails to load, and every
        model when the models directory cannot be listed."""
        report = ReloadReport()
        current = self._models
        try:
            candidates = self._candidates()
        except OSError as e:
            problem = (_unreadable(self.models_dir, self.models_dir, recursive=False) if isinstance(e, PermissionError)
                       else f"{self.models_dir}: cannot list it ({e.strerror or e})")
            if problem != self._dir_problem:
                report.models_dir_problem = self._dir_problem = problem
            return report
        self._dir_problem = ""
        fresh: dict[str, Served] = {}
        for name, path in candidates.items():
            old = current.get(name)
            signature = _signature(path)
            if (old is not None and old.signature == signature) or self._failed.get(name) == signature:
                if old is not None:
                    fresh[name] = old
                continue
            try:
                fresh[name] = Served.load(name, path)
                self._failed.pop(name, None)
                report.loaded.append(name)
            except (ArtifactError, OSError, ValueError) as e:
                report.failed[name] = _load_problem(path, e)
                self._failed[name] = signature
                if old is not None:
                    fresh[name] = old
        report.removed = sorted(set(current) - set(fresh))
        self._models = fresh  # the atomic swap
        return report


@dataclass(frozen=True)
class ServiceConfig:  # the defaults of the settings that set it (config.py)
    default_model: str = DEFAULT_MODEL
    ood_mahalanobis: float = OOD_MAHALANOBIS  # flag latents farther than this from the training latents
    ood_prior_mahalanobis: float = OOD_PRIOR_MAHALANOBIS  # ... from N(0, I), for "prior" latent_stats
    max_latents: int = MAX_LATENTS  # per request: the most the wire allows
    search_cache: int = 256  # latent-search answers kept (searches are deterministic: a hit is exact)


class ModelService:
    def __init__(self, store: ModelStore, config: ServiceConfig | None = None):
        self.store = store
        self.config = config or ServiceConfig()
        # (model name, artifact signature, search config, target) -> TiltLatent; a reloaded artifact
        # has a new signature, so its old answers are never served
        self._searches: dict[tuple, object] = {}

    def ood_limit(self, served: Served) -> float:
        """The Mahalanobis distance beyond which this model's latents are flagged (module docstring)."""
        return self.config.ood_prior_mahalanobis if served.latent_source == "prior" else self.config.ood_mahalanobis

    def _served(self, name: str) -> Served:
        models = self.store.models
        name = name or self.config.default_model
        if name not in models:
            known = ", ".join(sorted(models)) or "none"
            raise RequestError("unknown_model", f"unknown model {name!r}; served: {known}")
        return models[name]

    def trajectory(self, request: TrajectoryRequest, model_name: str = "") -> TrajectoryReply:
        """Decode the request's latents; the model is named by the key or, failing that, the request."""
        served = self._served(model_name or request.model)
        z = request.latents  # the codec guarantees (K, L), finite, K <= 10000, 2 <= n_waypoints <= 4096
        if served.decode is None:
            raise RequestError("bad_request", f"model {served.name!r} is a pose model; it has no trajectories")
        L = len(served.latent_mean)  # the model's latent size
        if z.shape[1] != L:
            raise RequestError("bad_request", f"latents must have {L} entries each for model {served.name!r}, "
                                              f"got shape {tuple(z.shape)}")
        if len(z) > self.config.max_latents:
            raise RequestError("bad_request", f"at most {self.config.max_latents} latents per request, got {len(z)}")
        n = request.n_waypoints
        poses, finite = served.decode(z, n)
        if not finite:  # the reply is built unchecked: never send a NaN
            raise RequestError("internal", f"model {served.name!r} produced non-finite poses for these latents")
        dist, flags = self.screen(served, z)
        # The request was validated by the codec and the poses just now: build the reply without
        # re-checking every field (TrajectoryReply.trusted).
        return TrajectoryReply.trusted(model=served.name, t_s=_times(n, request.duration_s), poses=poses,
                                       pose_names=served.model.names, flags=flags, latent_mahalanobis=dist,
                                       request_id=request.request_id)

    def latent_search(self, request: LatentSearchRequest, model_name: str = "") -> LatentSearchReply:
        """Latents for target start tilts (curvvae.latent_search), one answer per target, misses included."""
        served = self._served(model_name or request.model)
        m = served.model
        ref = request.reference_latent  # the codec guarantees 0..64 finite numbers
        if len(ref) not in (0, m.latent_dim):
            raise RequestError("bad_request", f"reference_latent must be empty (the training mean) or have "
                                              f"{m.latent_dim} entries for model {served.name!r}, got {len(ref)}")
        try:
            cfg = SearchConfig(tilt_tol_deg=request.tilt_tol_deg, azimuth_tol_deg=request.azimuth_tol_deg,
                               level_tol_deg=request.level_tol_deg, bound=request.latent_bound,
                               reference_latent=tuple(ref.tolist()) if len(ref) else None)
            result = self._search(served, request.tilt_deg.tolist(), cfg)
        except LatentSearchError as e:
            raise RequestError("bad_request", f"latent search on model {served.name!r}: {e}") from None
        rs = result.results
        try:  # checked construction: a search is not the hot path, and a model's NaN must not reach the wire
            return LatentSearchReply(
                model=served.name, target_tilt_deg=[r.target_tilt_deg for r in rs], reached=[r.reached for r in rs],
                latents=np.array([r.latent for r in rs]), tilt_deg=[r.tilt_deg for r in rs],
                azimuth_error_deg=[r.azimuth_error_deg for r in rs], prong_line_deg=[r.prong_line_deg for r in rs],
                latent_mahalanobis=[r.mahalanobis for r in rs], notes=[r.note for r in rs],
                reference_azimuth_deg=result.reference_azimuth_deg, prong_axis_fork=list(result.prong_axis_fork),
                request_id=request.request_id)
        except ProtoError as e:
            raise RequestError("internal", f"model {served.name!r}: the search produced an invalid answer ({e})") from None

    def _search(self, served: Served, targets: list[float], cfg: SearchConfig) -> SearchResult:
        """search_tilts, one target at a time through the cache (targets are searched independently anyway)."""
        key = (served.name, served.signature, cfg)
        cache = self._searches  # queries may run on several threads: work on one table, replace it whole
        found = {t: cache[(*key, t)] for t in dict.fromkeys(targets) if (*key, t) in cache}
        missing = [t for t in dict.fromkeys(targets) if t not in found]
        if missing:
            fresh = search_tilts(served.model, missing, cfg)
            if len(cache) + len(missing) > self.config.search_cache:
                cache = self._searches = {}  # rare and cheap to refill: no LRU bookkeeping on every hit
            for r in fresh.results:
                found[r.target_tilt_deg] = cache[(*key, r.target_tilt_deg)] = (r, fresh)
        hits = [found[t] for t in targets]
        first = hits[0][1]
        return SearchResult(family=first.family, config=cfg, reference_latent=first.reference_latent,
                            reference_azimuth_deg=first.reference_azimuth_deg,
                            prong_axis_fork=first.prong_axis_fork, results=tuple(r for r, _ in hits))

    def screen(self, served: Served, z: np.ndarray) -> tuple[np.ndarray, list[list[str]]]:
        """Per latent (K, L): its Mahalanobis distance to the model's latent distribution and the flags it
        earns (module docstring), from one C pass (`fused.latent_screen`)."""
        dist, bits, flagged = fused.latent_screen(z, served.screen_stats, self.ood_limit(served))
        if not flagged:  # most latents earn none
            return dist, [[] for _ in range(len(z))]
        far_flag = served.far_flag
        return dist, [[f for f, bit in ((far_flag, fused.SCREEN_FAR), (FLAG_OUTSIDE_RANGE, fused.SCREEN_OUTSIDE))
                       if b & bit] for b in bits.tolist()]

    def info(self, model_name: str = "") -> ModelInfo:
        served = self._served(model_name)
        meta = served.model.meta
        keep = ("family", "setting", "architecture", "normalisation", "pose_names", "pose_kinds", "training",
                "metrics", "latent_stats", "tilt_latents", "provenance", "created", "library_version",
                "weights_sha256")
        info = {k: meta[k] for k in keep if k in meta}
        info["data"] = {k: v for k, v in meta.get("data", {}).items() if k != "times"}
        info["path"] = str(served.path)
        info["source"] = artifact.source_line(meta)
        info["out_of_distribution"] = {
            "latent_stats": served.latent_source, "mahalanobis_limit": self.ood_limit(served),
            "flag": served.far_flag, "range_flag": FLAG_OUTSIDE_RANGE if served.latent_source == "training" else None,
            "reference": ("the training latents' Gaussian" if served.latent_source == "training"
                          else "the prior N(0, I) (the training latents are not published)")}
        return ModelInfo(model=served.name, info=info)

    def list(self) -> ModelList:
        rows = []
        for name, s in sorted(self.store.models.items()):
            m = s.model
            rows.append({"name": name, "family": m.family, "setting": "trajectory" if m.is_trajectory_model else "pose",
                         "latent_dim": m.latent_dim, "data_dim": m.data_dim,
                         "default": name == self.config.default_model, "source": artifact.source_line(m.meta),
                         "latent_stats": s.latent_source})
        return ModelList(models=rows)


@functools.lru_cache(maxsize=64)
def _times(n: int, duration_s: float) -> np.ndarray:
    """Waypoint times 0 .. duration (read-only, shared between replies)."""
    t = np.linspace(0.0, duration_s, n)
    t.flags.writeable = False
    return t
