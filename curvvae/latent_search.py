"""Latents for a target start tilt: the paper's way of choosing what the robot executes (section IV-D).

For each target tilt T (degrees off vertical) find a latent z in the box
|z_i| <= bound whose decoded start pose meets the paper's criterion:

  tilt        the prongs are T off vertical             |tilt - T| <= tilt_tol_deg
  direction   the fork leans the same way as at the     |azimuth - reference| <= azimuth_tol_deg
              reference latent (default: the training    (not applied when T < AZIMUTH_MIN_TILT_DEG:
              latents' mean), so it approaches from       a near-vertical fork has no direction)
              the same side
  level       no prong lower than the others: the       |prong line| <= level_tol_deg
              prong line (curvvae.fork) is horizontal

and, among the latents that do, the one closest to the training latents
(smallest Mahalanobis distance), so the trajectory is in-distribution.

A reached latent may still lie too far out for the robot: the model server
flags a latent beyond OOD_MAHALANOBIS (OOD_PRIOR_MAHALANOBIS for a model whose
latent_stats are the prior) and the planner refuses flagged latents. Such an
answer is reached but not `executable`, says so in its `warning`, and `store`
refuses it.

Method (deterministic for a model and a config): each criterion is a residual
in units of its tolerance, plus `mahalanobis_weight` times the whitened
offset from the training mean; seeded uniform starts in the box, the
reference and the mean are scored, the best `refine` are polished with
Levenberg-Marquardt (finite-difference Jacobians, every start in one batched
decode, steps projected onto the box). Targets are searched independently, so
a target's answer does not depend on which others were asked for.

Pure: no Zenoh, no files; the model server and the CLI both call `search_tilts`.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from curvvae import __version__, artifact, fork
from curvvae.model import LatentModel
from curvvae_proto.messages import SEARCH_AZIMUTH_TOL_DEG, SEARCH_BOUND, SEARCH_LEVEL_TOL_DEG, SEARCH_TILT_TOL_DEG

AZIMUTH_MIN_TILT_DEG = 5.0
MAX_TARGETS = 16
# The model server's defaults (its settings of the same names) for how far, in Mahalanobis units, a latent
# may lie from its model's latents before it is flagged out of distribution and the planner refuses it:
# from the training latents (latent_stats source "training"), and from the prior N(0, I) ("prior").
OOD_MAHALANOBIS = 5.0
OOD_PRIOR_MAHALANOBIS = 5.0


class LatentSearchError(ValueError):
    """A search that cannot be run as asked (bad target, config or model); the message says what."""


def _check_range(name: str, value, lo: float, hi: float, *, lo_open: bool = True) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise LatentSearchError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v) or (v <= lo if lo_open else v < lo) or v > hi:
        raise LatentSearchError(f"{name}: expected a number in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")
    return v


@dataclass(frozen=True)
class SearchConfig:
    """How close is close enough, where to look, and how hard."""

    # the wire's defaults (a LatentSearchRequest that gives none gets these), so that a search asked of the
    # model server and one run here on an artifact are the same search
    tilt_tol_deg: float = SEARCH_TILT_TOL_DEG
    azimuth_tol_deg: float = SEARCH_AZIMUTH_TOL_DEG
    level_tol_deg: float = SEARCH_LEVEL_TOL_DEG
    bound: float = SEARCH_BOUND  # the box |z_i| <= bound, latent units (the prior's +-3 sigma, as in the paper)
    reference_latent: tuple[float, ...] | None = None  # None: the training latents' mean
    prong_axis_fork: tuple[float, float, float] | None = None  # None: the fork's (curvvae.fork.PRONG_LINE_FORK)
    mahalanobis_weight: float = 0.05  # cost of one unit of Mahalanobis distance, in tolerances
    starts: int = 64  # seeded uniform starts in the box
    refine: int = 8  # best starts polished by Levenberg-Marquardt
    iterations: int = 60
    seed: int = 0

    def __post_init__(self) -> None:
        _check_range("tilt_tol_deg", self.tilt_tol_deg, 0.0, 10.0)
        _check_range("azimuth_tol_deg", self.azimuth_tol_deg, 0.0, 180.0)
        _check_range("level_tol_deg", self.level_tol_deg, 0.0, 90.0)
        _check_range("bound", self.bound, 0.0, 100.0)
        _check_range("mahalanobis_weight", self.mahalanobis_weight, 0.0, 100.0, lo_open=False)
        for name, lo, hi in (("starts", 0, 100_000), ("refine", 1, 1000), ("iterations", 1, 10_000)):
            v = getattr(self, name)
            if type(v) is not int or not lo <= v <= hi:
                raise LatentSearchError(f"{name}: expected an integer in {lo}..{hi}, got {v!r}")
        if type(self.seed) is not int:
            raise LatentSearchError(f"seed: expected an integer, got {self.seed!r}")
        if self.prong_axis_fork is not None:
            try:
                object.__setattr__(self, "prong_axis_fork", tuple(fork.check_axis(self.prong_axis_fork).tolist()))
            except ValueError as e:
                raise LatentSearchError(str(e)) from None
        if self.reference_latent is not None:
            ref = np.asarray(self.reference_latent, dtype=np.float64)
            if ref.ndim != 1 or not np.all(np.isfinite(ref)):
                raise LatentSearchError(f"reference_latent: expected finite numbers, got {self.reference_latent!r}")
            object.__setattr__(self, "reference_latent", tuple(ref.tolist()))

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TiltLatent:
    """The answer for one target: the latent, what its start pose achieves, and whether that is enough."""

    target_tilt_deg: float
    reached: bool
    latent: tuple[float, ...]
    tilt_deg: float
    azimuth_deg: float
    azimuth_error_deg: float  # azimuth - reference, in (-180, 180]
    prong_line_deg: float
    mahalanobis: float  # to the training latents (a "prior" model's: to N(0, I))
    mahalanobis_limit: float  # the planner refuses latents farther out (module docstring)
    note: str = ""  # why it was not reached; "" when it was
    warning: str = ""  # why the planner refuses it although it was reached; "" when it does not

    @property
    def tilt_error_deg(self) -> float:
        return self.tilt_deg - self.target_tilt_deg

    @property
    def executable(self) -> bool:
        """Reached, and near enough to the model's latents that the planner executes it."""
        return self.reached and self.mahalanobis <= self.mahalanobis_limit

    def to_dict(self) -> dict:
        return {**asdict(self), "latent": list(self.latent), "tilt_error_deg": self.tilt_error_deg,
                "executable": self.executable}


@dataclass(frozen=True)
class SearchResult:
    family: str
    config: SearchConfig
    reference_latent: tuple[float, ...]
    reference_azimuth_deg: float
    prong_axis_fork: tuple[float, float, float]
    results: tuple[TiltLatent, ...]
    seconds: float = field(default=0.0, compare=False)

    @property
    def all_reached(self) -> bool:
        return all(r.reached for r in self.results)

    @property
    def all_executable(self) -> bool:
        return all(r.executable for r in self.results)

    def unreached(self) -> list[TiltLatent]:
        return [r for r in self.results if not r.reached]

    def to_dict(self) -> dict:
        return {"family": self.family, "config": self.config.to_dict(), "reference_latent": list(self.reference_latent),
                "reference_azimuth_deg": self.reference_azimuth_deg, "prong_axis_fork": list(self.prong_axis_fork),
                "results": [r.to_dict() for r in self.results], "all_reached": self.all_reached,
                "all_executable": self.all_executable, "seconds": self.seconds}


def check_targets(tilts_deg) -> list[float]:
    """Targets: 1..MAX_TARGETS finite angles in [0, 180] degrees."""
    try:
        values = [float(t) for t in np.atleast_1d(np.asarray(tilts_deg, dtype=np.float64)).tolist()]
    except (TypeError, ValueError):
        raise LatentSearchError(f"tilt: expected angles in degrees, got {tilts_deg!r}") from None
    if not 1 <= len(values) <= MAX_TARGETS:
        raise LatentSearchError(f"tilt: expected 1..{MAX_TARGETS} target angles, got {len(values)}")
    for t in values:
        if not (math.isfinite(t) and 0.0 <= t <= 180.0):
            raise LatentSearchError(f"tilt: expected angles in [0, 180] degrees off vertical, got {t!r}")
    return values


class _Problem:
    """The residuals of one target for a batch of latents (everything in units of its tolerance)."""

    def __init__(self, model: LatentModel, target: float, cfg: SearchConfig, ref_az: float, axis: np.ndarray,
                 mean: np.ndarray, whiten: np.ndarray):
        self.model, self.target, self.cfg, self.ref_az, self.axis = model, target, cfg, ref_az, axis
        self.mean, self.whiten = mean, whiten
        self.use_azimuth = target >= AZIMUTH_MIN_TILT_DEG

    def measure(self, z: np.ndarray) -> dict[str, np.ndarray]:
        q = fork.start_quats(self.model, z)
        d = (z - self.mean) @ self.whiten.T  # (K, L) whitened offsets: |d| is the Mahalanobis distance
        az = fork.azimuth_deg(q)
        return {"tilt": fork.tilt_deg(q), "azimuth": az, "az_err": fork.wrap_deg(az - self.ref_az),
                "level": fork.prong_line_deg(q, self.axis), "white": d,
                "mahalanobis": np.sqrt((d * d).sum(axis=1))}

    def residuals(self, z: np.ndarray) -> np.ndarray:
        m, c = self.measure(z), self.cfg
        az = m["az_err"] / c.azimuth_tol_deg if self.use_azimuth else np.zeros(len(z))
        crit = np.stack([(m["tilt"] - self.target) / c.tilt_tol_deg, az, m["level"] / c.level_tol_deg], axis=1)
        return np.concatenate([crit, c.mahalanobis_weight * m["white"]], axis=1)  # (K, 3 + L)

    def reached(self, m: dict[str, np.ndarray]) -> np.ndarray:
        c = self.cfg
        ok = (np.abs(m["tilt"] - self.target) <= c.tilt_tol_deg) & (np.abs(m["level"]) <= c.level_tol_deg)
        if self.use_azimuth:
            ok &= np.abs(m["az_err"]) <= c.azimuth_tol_deg
        return ok


def _levenberg_marquardt(problem: _Problem, z: np.ndarray, bound: float, iterations: int) -> np.ndarray:
    """Polish every row of z (S, L) at once; steps are projected onto the box."""
    S, L = z.shape
    h = 1e-3  # finite-difference step, latent units (the float32 decoders resolve ~1e-6)
    eye = np.eye(L)
    lam = np.full(S, 1e-2)
    r = problem.residuals(z)
    cost = (r * r).sum(axis=1)
    active = np.ones(S, dtype=bool)
    for _ in range(iterations):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        za = z[idx]
        # one decode for all active rows and their L perturbations: (A, 1 + L, L) -> flat
        batch = za[:, None, :] + np.concatenate([np.zeros((1, L)), h * eye])[None]
        rb = problem.residuals(batch.reshape(-1, L)).reshape(idx.size, 1 + L, -1)
        J = (rb[:, 1:, :] - rb[:, :1, :]).transpose(0, 2, 1) / h  # (A, m, L)
        ra = rb[:, 0, :]
        JtJ = J.transpose(0, 2, 1) @ J
        g = (J.transpose(0, 2, 1) @ ra[:, :, None])[..., 0]
        # Marquardt scaling, floored: with more latents than criteria JtJ is singular along the free directions
        diag = np.diagonal(JtJ, axis1=1, axis2=2)
        diag = np.maximum(diag, 1e-6 * diag.max(axis=1, keepdims=True) + 1e-12)
        damp = lam[idx, None, None] * diag[:, :, None] * eye
        step = -np.linalg.solve(JtJ + damp, g[:, :, None])[..., 0]
        z_new = np.clip(za + step, -bound, bound)
        r_new = problem.residuals(z_new)
        cost_new = (r_new * r_new).sum(axis=1)
        better = cost_new < cost[idx]
        moved = np.abs(z_new - za).max(axis=1)
        z[idx[better]] = z_new[better]
        converged = better & ((cost[idx] - cost_new) <= 1e-12 * np.maximum(cost[idx], 1e-30) + 1e-15)
        cost[idx[better]] = cost_new[better]
        lam[idx] = np.where(better, np.maximum(lam[idx] / 3.0, 1e-7), lam[idx] * 4.0)
        converged |= (moved < 1e-9) | (lam[idx] > 1e8)
        active[idx[converged]] = False
    return z


def search_tilts(model: LatentModel, tilts_deg, config: SearchConfig | None = None) -> SearchResult:
    """Find one latent per target tilt (degrees off vertical); see the module docstring."""
    t0 = time.perf_counter()
    cfg = config or SearchConfig()
    targets = check_targets(tilts_deg)
    L = model.latent_dim
    if L < 1:
        raise LatentSearchError(f"model {model.family!r} has no latents to search (latent_dim {L})")
    if model.quat_slice is None:
        raise LatentSearchError(f"model {model.family!r} decodes no orientation (pose kinds {model.kinds})")
    try:
        mean, cov = fork.latent_gaussian(model)
    except ValueError as e:
        raise LatentSearchError(str(e)) from None
    # whitening W with |W (z - mean)| = Mahalanobis distance; pseudo-inverse for a singular covariance
    w, v = np.linalg.eigh(cov)
    inv_sqrt = np.where(w > 1e-12 * max(float(w.max()), 1e-300), 1.0 / np.sqrt(np.clip(w, 1e-300, None)), 0.0)
    whiten = (v * inv_sqrt) @ v.T
    ref = mean if cfg.reference_latent is None else np.asarray(cfg.reference_latent, dtype=np.float64)
    if ref.shape != (L,):
        raise LatentSearchError(f"reference_latent: expected {L} numbers for this model, got {len(ref)}")
    axis = fork.PRONG_LINE_FORK if cfg.prong_axis_fork is None else np.asarray(cfg.prong_axis_fork)
    q_ref = fork.start_quats(model, ref[None])
    ref_tilt = float(fork.tilt_deg(q_ref)[0])
    ref_az = float(fork.azimuth_deg(q_ref)[0])
    if ref_tilt < AZIMUTH_MIN_TILT_DEG:
        raise LatentSearchError(f"reference latent {ref.round(3).tolist()}: its prongs are {ref_tilt:.1f} deg off "
                                f"vertical (< {AZIMUTH_MIN_TILT_DEG:g}), so it has no approach direction; "
                                f"give a reference latent that leans")
    prior = artifact.latent_stats_source(model.meta) == "prior"
    limit = OOD_PRIOR_MAHALANOBIS if prior else OOD_MAHALANOBIS
    b = cfg.bound
    rng = np.random.default_rng(cfg.seed)
    starts = np.concatenate([np.clip(np.stack([ref, mean]), -b, b), rng.uniform(-b, b, (cfg.starts, L))])
    results = []
    for target in targets:
        problem = _Problem(model, target, cfg, ref_az, axis, mean, whiten)
        r = problem.residuals(starts)
        order = np.argsort((r * r).sum(axis=1), kind="stable")[:cfg.refine]
        z = _levenberg_marquardt(problem, starts[order].copy(), b, cfg.iterations)
        m = problem.measure(z)
        ok = problem.reached(m)
        r = problem.residuals(z)
        cost = (r * r).sum(axis=1)
        # among those that meet the criterion the most in-distribution one, else the closest miss
        pick = int(np.flatnonzero(ok)[np.argmin(m["mahalanobis"][ok])]) if ok.any() else int(np.argmin(cost))
        one = {k: float(v[pick]) for k, v in m.items() if k != "white"}
        note = "" if ok[pick] else _why_not(target, one, problem, cfg)
        warning = ""
        if ok[pick] and one["mahalanobis"] > limit:
            warning = (f"tilt {target:g} deg: reached, but {one['mahalanobis']:.2f} Mahalanobis units from "
                       f"{'the prior N(0, I)' if prior else 'the training latents'}: the planner refuses latents "
                       f"more than {limit:g} out (the model server's default "
                       f"{'ood_prior_mahalanobis' if prior else 'ood_mahalanobis'})")
        results.append(TiltLatent(target_tilt_deg=target, reached=bool(ok[pick]), latent=tuple(z[pick].tolist()),
                                  tilt_deg=one["tilt"], azimuth_deg=one["azimuth"], azimuth_error_deg=one["az_err"],
                                  prong_line_deg=one["level"], mahalanobis=one["mahalanobis"],
                                  mahalanobis_limit=limit, note=note, warning=warning))
    return SearchResult(family=model.family, config=cfg, reference_latent=tuple(ref.tolist()),
                        reference_azimuth_deg=ref_az, prong_axis_fork=tuple(axis.tolist()), results=tuple(results),
                        seconds=time.perf_counter() - t0)


def _why_not(target: float, m: dict, problem: _Problem, cfg: SearchConfig) -> str:
    misses = []
    if abs(m["tilt"] - target) > cfg.tilt_tol_deg:
        misses.append(f"tilt {m['tilt']:.1f} deg (needs {target:g} +- {cfg.tilt_tol_deg:g})")
    if problem.use_azimuth and abs(m["az_err"]) > cfg.azimuth_tol_deg:
        misses.append(f"azimuth off by {m['az_err']:+.1f} deg (allowed +- {cfg.azimuth_tol_deg:g})")
    if abs(m["level"]) > cfg.level_tol_deg:
        misses.append(f"prong line {m['level']:+.1f} deg off level (allowed +- {cfg.level_tol_deg:g})")
    return (f"tilt {target:g} deg is not reachable with |z_i| <= {cfg.bound:g}: the closest start pose has "
            + ", ".join(misses))


def stored_tilt_latents(model: LatentModel) -> dict[float, np.ndarray]:
    """The latents stored with an artifact by `curvvae latent-search --store`: tilt (deg) -> (L,) latent."""
    return {float(k): np.asarray(v, dtype=np.float64) for k, v in (model.meta.get("tilt_latents") or {}).items()}


def tilt_key(tilt_deg: float) -> str:
    """How a tilt names its entry in model.json's tilt_latents: '30', '45', '22.5'."""
    return format(float(tilt_deg), "g")


def store(path, result: SearchResult) -> dict:
    """Write a search's latents into an artifact's model.json (tilt_latents + tilt_latent_search); all or nothing.

    Both tables are replaced by this search's, so the stored latents and their provenance always agree.
    A latent the planner would refuse (not `executable`) is never stored.
    """
    refused = [r.note or r.warning for r in result.results if not r.executable]
    if refused:
        raise LatentSearchError("nothing stored: " + "; ".join(refused))
    table = {tilt_key(r.target_tilt_deg): list(r.latent) for r in result.results}
    provenance = {**{k: v for k, v in result.to_dict().items() if k not in ("results", "seconds", "all_reached")},
                  "library_version": __version__,
                  "results": {tilt_key(r.target_tilt_deg): r.to_dict() for r in result.results}}
    return artifact.update_meta(path, {"tilt_latents": table, "tilt_latent_search": provenance})
