"""Are the latents interpretable (Fig. 5)? Numbers for what the latent-sweep plot shows.

  latent_rotations   for each latent direction, the rotation it applies to the
                     fork's start pose: the relative rotation R+ R-^T between the
                     start orientations at centre - delta and centre + delta
                     (world frame), as an axis and an angle, plus the start tilt,
                     azimuth and prong line at both ends
  style_correlation  on synthetic data: Pearson correlation between each learned
                     latent (noiseless embedding of the training demonstrations)
                     and each of the generator's style factors (synth.py), and the
                     R^2 of each factor regressed linearly on all latents

Pure: takes loaded models and demonstration sets, never reads files itself
(`demo_styles` takes an already parsed truth.json).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from curvvae import fork
from curvvae.data.demos import DataError, DemoSet
from curvvae.data.geometry import quat_conjugate, quat_multiply
from curvvae.evaluate import Split
from curvvae.model import LatentModel

# The synthetic generator's style vector (synth.py): what each component does to the start pose.
STYLE_FACTORS = ("s0", "s1", "s2")
STYLE_MEANINGS = {"s0": "rotation about the vertical (50 deg * s0)",
                  "s1": "handle toward/away (13 * s1 + 21 * max(s1, 0)^2 deg, about the horizontal across the tines)",
                  "s2": "handle left/right (12 deg * s2, about the tines' heading)"}


@dataclass(frozen=True)
class LatentRotation:
    latent: int  # 0-based
    delta: float  # latent units either side of the centre
    axis: tuple[float, float, float]  # unit rotation axis, world frame
    angle_deg: float  # rotation from centre - delta to centre + delta, in [0, 180]
    nearest_axis: str  # the world axis the rotation axis is closest to
    off_axis_deg: float  # angle between the rotation axis and that world axis
    tilt_deg: tuple[float, float]  # start tilt at centre - delta, centre + delta
    azimuth_deg: tuple[float, float]
    prong_line_deg: tuple[float, float]
    start_shift_mm: float  # distance between the two start positions

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def relative_rotation(q_from: np.ndarray, q_to: np.ndarray) -> tuple[np.ndarray, float]:
    """Axis (world frame, unit) and angle (deg, [0, 180]) of R with R(q_to) = R R(q_from)."""
    rel = quat_multiply(q_to, quat_conjugate(q_from))
    rel = rel if rel[0] >= 0 else -rel  # the short way round
    s = float(np.linalg.norm(rel[1:]))
    angle = math.degrees(2.0 * math.atan2(s, float(rel[0])))
    axis = rel[1:] / s if s > 0 else np.array([0.0, 0.0, 1.0])
    return axis, angle


def latent_rotations(model: LatentModel, delta: float = 1.0, centre: np.ndarray | None = None,
                     prong_axis_fork: np.ndarray | None = None) -> list[LatentRotation]:
    """One LatentRotation per latent; centre defaults to the training latents' mean."""
    if not (math.isfinite(delta) and delta > 0):
        raise ValueError(f"delta: expected a positive number of latent units, got {delta!r}")
    L = model.latent_dim
    mean, _ = fork.latent_gaussian(model)
    c = mean if centre is None else np.asarray(centre, dtype=np.float64)
    if c.shape != (L,):
        raise ValueError(f"centre: expected {L} numbers, got shape {c.shape}")
    axis_fork = fork.PRONG_LINE_FORK if prong_axis_fork is None else fork.check_axis(prong_axis_fork)
    ends = np.repeat(c[None], 2 * L, axis=0)  # rows 2i, 2i+1: latent i at centre - delta, centre + delta
    for i in range(L):
        ends[2 * i, i] -= delta
        ends[2 * i + 1, i] += delta
    poses = fork.start_poses(model, ends)
    q = poses[:, model.quat_slice]
    tilt, az, level = fork.tilt_deg(q), fork.azimuth_deg(q), fork.prong_line_deg(q, axis_fork)
    pos = [k for k, kind in enumerate(model.kinds) if kind == "position"]
    out = []
    for i in range(L):
        a, b = 2 * i, 2 * i + 1
        axis, angle = relative_rotation(q[a], q[b])
        name, off = fork.describe_axis(axis)
        shift = float(np.linalg.norm(poses[b, pos] - poses[a, pos])) * 1000.0 if pos else 0.0
        out.append(LatentRotation(latent=i, delta=float(delta), axis=tuple(axis.tolist()), angle_deg=angle,
                                  nearest_axis=name, off_axis_deg=off, tilt_deg=(float(tilt[a]), float(tilt[b])),
                                  azimuth_deg=(float(az[a]), float(az[b])),
                                  prong_line_deg=(float(level[a]), float(level[b])), start_shift_mm=shift))
    return out


def demo_styles(demos: DemoSet, truth: dict | None = None) -> np.ndarray:
    """(N, 3) true style vectors of the demonstrations, from truth.json (by recording) or the set's metadata.

    A demonstration's id is "<recording>#<attempt>"; its style is the recording's (a second attempt in the
    same recording differs from it by ~0.05, see synth.py).
    """
    if truth is not None:
        recs = truth.get("recordings") if isinstance(truth, dict) else None
        if not isinstance(recs, dict):
            raise DataError("truth: expected a synth truth.json with a 'recordings' table")
        styles = []
        for demo_id in demos.ids:
            key = demo_id.split("#")[0]
            if key not in recs or "style" not in recs[key]:
                raise DataError(f"truth: no style for demonstration {demo_id!r} (recording {key!r} not in truth.json;"
                                f" is it the truth of the raw data these demonstrations were cleaned from?)")
            styles.append(recs[key]["style"])
    else:
        styles = demos.meta.get("style_truth")
        if not styles or any(s is None for s in styles):
            raise DataError("these demonstrations carry no true styles (not cleaned from synthetic data with its "
                            "truth.json); pass --truth RAW_DIR/truth.json")
    a = np.asarray(styles, dtype=np.float64)
    if a.shape != (len(demos.ids), len(STYLE_FACTORS)) or not np.all(np.isfinite(a)):
        raise DataError(f"true styles: expected ({len(demos.ids)}, {len(STYLE_FACTORS)}) finite numbers, got {a.shape}")
    return a


@dataclass(frozen=True)
class StyleCorrelation:
    family: str
    n: int  # demonstrations used
    which: str  # "train" (the model's training split) or "all" (data it was not trained on)
    corr: tuple[tuple[float, ...], ...]  # (L, 3): corr[i][j] = Pearson r of latent i and factor j
    r2: tuple[float, ...]  # (3,): R^2 of factor j regressed on all latents (with intercept)

    def best(self) -> list[tuple[str, float]]:
        """Per latent: the factor it correlates with most, and that r."""
        c = np.asarray(self.corr)
        return [(STYLE_FACTORS[int(np.argmax(np.abs(row)))], float(row[np.argmax(np.abs(row))])) for row in c]

    def to_dict(self) -> dict:
        return {"family": self.family, "n": self.n, "which": self.which, "factors": list(STYLE_FACTORS),
                "corr": [list(r) for r in self.corr], "r2": list(self.r2),
                "best": [{"factor": f, "r": r} for f, r in self.best()]}


def _pearson(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, A), (N, B) -> (A, B) Pearson r; 0 where a column is constant."""
    a = a - a.mean(0)
    b = b - b.mean(0)
    na, nb = np.linalg.norm(a, axis=0), np.linalg.norm(b, axis=0)
    denom = np.outer(na, nb)
    return np.divide(a.T @ b, denom, out=np.zeros((a.shape[1], b.shape[1])), where=denom > 0)


def style_correlation(model: LatentModel, demos: DemoSet, styles: np.ndarray) -> StyleCorrelation:
    """Correlate the model's latents of its training demonstrations with their true styles (N, 3).

    On the data the model was trained on (same fingerprint) only its training split is used;
    on any other set every demonstration is.
    """
    if not model.is_trajectory_model:
        raise ValueError(f"{model.family}: a pose model has one latent per pose, not per demonstration; "
                         f"correlating with demonstration styles needs a trajectory model")
    styles = np.asarray(styles, dtype=np.float64)
    if styles.shape[0] != demos.poses.shape[0]:
        raise ValueError(f"styles: {styles.shape[0]} rows for {demos.poses.shape[0]} demonstrations")
    if model.meta.get("data", {}).get("fingerprint") == demos.fingerprint() and "split" in model.meta:
        idx, which = np.asarray(Split.from_dict(model.meta["split"]).train, dtype=int), "train"
    else:
        idx, which = np.arange(demos.poses.shape[0]), "all"
    if len(idx) < 3:
        raise ValueError(f"need at least 3 demonstrations to correlate, got {len(idx)}")
    z = model.trajectory_latents(model.normaliser.forward(demos.poses[idx]), demos.t)  # (N, L) noiseless
    s = styles[idx]
    corr = _pearson(z, s)
    X = np.concatenate([np.ones((len(z), 1)), z], axis=1)
    coef, *_ = np.linalg.lstsq(X, s, rcond=None)
    resid = s - X @ coef
    var = ((s - s.mean(0)) ** 2).sum(0)
    r2 = np.where(var > 0, 1.0 - (resid ** 2).sum(0) / np.where(var > 0, var, 1.0), 0.0)
    return StyleCorrelation(family=model.family, n=int(len(idx)), which=which,
                            corr=tuple(tuple(float(v) for v in row) for row in corr),
                            r2=tuple(float(v) for v in r2))


# --- what the decoded motions look like --------------------------------------------------------

def motion_quantities(poses: np.ndarray, quat: slice = slice(3, 7)) -> dict[str, np.ndarray]:
    """(K, n, 7) metric trajectories -> {quantity: (K,)}, in this order:

      span_x_mm, span_y_mm, span_z_mm   extent of the tip's path along x (forward), y (left), z (up)
      start_z_mm, lowest_z_mm, end_z_mm heights of the start, the lowest point and the end
      path_mm                           length of the tip's path
      start_tilt_deg                    start tilt of the tines off vertical (curvvae.fork)
      centre_line_deg                   start angle of the fork's centre line off vertical
      rotation_deg                      rotation of the fork from start to end
    """
    p_mm = np.asarray(poses[..., :3], dtype=np.float64) * 1e3
    q0, q1 = poses[:, 0, quat], poses[:, -1, quat]
    span = p_mm.max(axis=1) - p_mm.min(axis=1)
    dot = np.clip(np.abs((q0 * q1).sum(axis=1)), 0.0, 1.0)
    return {"span_x_mm": span[:, 0], "span_y_mm": span[:, 1], "span_z_mm": span[:, 2],
            "start_z_mm": p_mm[:, 0, 2], "lowest_z_mm": p_mm[:, :, 2].min(axis=1), "end_z_mm": p_mm[:, -1, 2],
            "path_mm": np.linalg.norm(np.diff(p_mm, axis=1), axis=2).sum(axis=1),
            "start_tilt_deg": fork.tilt_deg(q0), "centre_line_deg": fork.off_down_deg(fork.centre_line(q0)),
            "rotation_deg": np.degrees(2.0 * np.arccos(dot))}


def motion_stats(model: LatentModel, samples: int = 300, seed: int = 0, n: int = 64) -> dict[str, dict[str, float]]:
    """Median and 5th / 95th percentiles of each `motion_quantities` entry over `samples` decoded motions.

    The latents are seeded draws from the model's latent Gaussian (`fork.latent_draws`: its training
    latents, or the prior where those are unknown), so two models are compared on what each calls typical.
    """
    if not model.is_trajectory_model or model.quat_slice is None:
        raise ValueError(f"model {model.family!r}: motion statistics need a trajectory model of fork poses")
    if not 1 <= samples <= 100_000:
        raise ValueError(f"samples: expected 1..100000, got {samples}")
    values = motion_quantities(model.decode(fork.latent_draws(model, samples, seed), n), model.quat_slice)
    return {k: {"p50": float(np.median(v)), "p5": float(np.percentile(v, 5)), "p95": float(np.percentile(v, 95))}
            for k, v in values.items()}


def tilt_reach(model: LatentModel, targets=tuple(range(20, 71, 5)), bound: float = 6.0, config=None) -> list:
    """Per target start tilt, the latent search's answer inside |z_i| <= bound (`latent_search.TiltLatent`).

    The search takes, among the latents that meet the paper's criteria, the one nearest the model's
    latent Gaussian, so each answer's `mahalanobis` is how far out of the model's distribution that tilt
    lies; `reached` False means no latent in the box meets them. Targets are searched MAX_TARGETS at a time.
    """
    from dataclasses import replace

    from curvvae.latent_search import MAX_TARGETS, SearchConfig, search_tilts

    grid = [float(t) for t in targets]
    cfg = replace(config or SearchConfig(), bound=float(bound))
    return [r for lo in range(0, len(grid), MAX_TARGETS)
            for r in search_tilts(model, grid[lo:lo + MAX_TARGETS], cfg).results]


def fork_frame_evidence(model: LatentModel, samples: int = 300, seed: int = 0) -> dict:
    """What a model's start poses say about the fork frame (docs/reproduction.md, "the fork frame").

    Over seeded draws from the model's latent Gaussian, percentiles (5, 50, 95) of: the centre line's
    angle off vertical (what the tilt would be if the tines ran along the fork frame's +z), the tines'
    tilt (PRONGS_FORK), the authors' start angle (their notebook's measure), the gap between those two,
    and the elevations of the fork frame's x (our prong line) and y; plus the axis across the tines that
    these start poses hold most level, as its angle from x about the tines.
    """
    q = fork.start_quats(model, fork.latent_draws(model, samples, seed))
    tilt, authors = fork.tilt_deg(q), fork.authors_start_angle_deg(q)
    level = fork.level_axis(q)
    across = np.cross(fork.PRONGS_FORK, fork.PRONG_LINE_FORK)
    pct = lambda v: [float(x) for x in np.percentile(v, (5, 50, 95))]  # noqa: E731
    return {"samples": samples, "centre_line_deg": pct(fork.off_down_deg(fork.centre_line(q))),
            "tine_tilt_deg": pct(tilt), "authors_angle_deg": pct(authors),
            "authors_minus_tilt_deg": pct(authors - tilt),
            "x_elevation_deg": pct(np.abs(fork.prong_line_deg(q))),
            "y_elevation_deg": pct(np.abs(fork.prong_line_deg(q, np.array([0.0, 1.0, 0.0])))),
            "level_axis_from_x_deg": float(np.degrees(np.arctan2(level @ across, level @ fork.PRONG_LINE_FORK)))}
