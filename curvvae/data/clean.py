"""The paper's cleaning pipeline: raw fork recordings -> aligned 64-sample attempts (a DemoSet).

Nine steps (paper section IV-A; docs/dataset.md has them with their sources):

1. raw marker pose -> fork-tip pose in the robot-style frame (raw.marker_to_tip_pose);
2. drop left-to-right recordings (lateral plate->mouth travel against the majority);
3. split each recording into down+up attempts by height with hysteresis;
4. drop re-acquisition attempts (start below `lift_m`) and complicated ones
   (they split again under a fine hysteresis);
5. impact = max F_z inside the attempt; first food contact / last table contact
   from a running linear model of F_z and a t-score threshold; drop attempts
   whose contact is shorter than `min_contact_samples`;
6. truncate to start at most 1 cm above the first-contact height and end at the
   last sample at most 4 cm above the attempt's lowest point;
7. drop orientation outliers (iterated Mahalanobis test on the attempts' mean
   quaternions);
8. resample to 64 samples on [0, 1]; translate so the max-force sample is at
   X/Y = 0 and the lowest height at Z = 0;
9. fit the normaliser (DemoSet.from_poses).

Every constant is a documented field of `CleaningConfig`. Each dropped attempt
keeps the reason code of the first step that dropped it, so the funnel and
the synthetic truth (synth.py) speak the same language.

The helpers below work on plain height / force / pose arrays of any dimension;
only `clean_recordings` knows the fork layout. Never modifies the raw files,
never prints (the CLI does).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .demos import FORK_POSE_KINDS, FORK_POSE_NAMES, DataError, DemoSet, Normaliser
from .geometry import canonical_hemisphere, quat_normalize
from .raw import REFERENCE_FORK_QUAT, Recording, read_dataset

# Reason codes: the first cleaning step that drops an attempt (also used in synth truth.json).
REASON_LEFT_TO_RIGHT = "left_to_right"  # step 2
REASON_REACQUISITION = "reacquisition"  # step 4
REASON_COMPLICATED = "complicated"  # step 4
REASON_NO_IMPACT = "no_impact"  # step 5
REASON_TRUNCATED_AWAY = "truncated_away"  # step 6 left fewer than 2 samples (should not happen on sane data)
REASON_ORIENTATION_OUTLIER = "orientation_outlier"  # step 7
REASONS = (
    REASON_LEFT_TO_RIGHT, REASON_REACQUISITION, REASON_COMPLICATED,
    REASON_NO_IMPACT, REASON_TRUNCATED_AWAY, REASON_ORIENTATION_OUTLIER,
)
TRUTH_FILE = "truth.json"


@dataclass(frozen=True)
class CleaningConfig:
    """Every constant of the pipeline, with the paper's values as defaults."""

    # step 2: left-to-right demonstrations
    lateral_dim: int = 1  # pose index of the sideways axis (robot frame Y, left)
    min_travel_m: float = 0.02  # plate->mouth sideways travel below this is no evidence of direction
    # step 3: segmentation
    height_dim: int = 2  # pose index of the height (robot frame Z, up)
    turn_hysteresis_m: float = 0.02  # height must reverse by this much to count as a turn
    lift_m: float = 0.05  # segmentation starts once the fork is first lifted above this
    descent_m: float = 0.09  # a descent counts as an attempt only if it goes below this
    # step 4
    complicated_hysteresis_m: float = 0.001  # attempts that split again at this hysteresis are dropped
    # step 5: contact from the force signal
    force_dim: int = 2  # wrench column of the axial force F_z
    contact_window_samples: int = 20  # running linear model fitted to this many preceding samples
    contact_t_score: float = 5.0  # a sample is in contact when its t-score against the model exceeds this
    contact_gap_samples: int = 10  # ...ending this many samples before the one tested (slow ramps still fire)
    contact_confirm_samples: int = 3  # ...for this many consecutive samples (rejects single noise spikes)
    force_noise_floor_n: float = 0.005  # lower bound of the model's residual std (quantised/flat signals)
    min_contact_samples: int = 10  # shorter contact = the sensor did not detect food impact
    # step 6: truncation
    start_above_contact_m: float = 0.01
    end_above_lowest_m: float = 0.04
    # step 7: orientation outliers
    outlier_mahalanobis_sq: float = 25.0
    outlier_max_iterations: int = 100
    # steps 8-9
    n_samples: int = 64
    xy_anchor: str = "max_force"  # "max_force" (paper text) or "lowest" (authors' notebooks)
    quat_ratio: float = Normaliser.quat_ratio

    def __post_init__(self) -> None:
        if self.xy_anchor not in ("max_force", "lowest"):
            raise DataError(f"cleaning config: xy_anchor {self.xy_anchor!r}, expected 'max_force' or 'lowest'")
        positive = ("turn_hysteresis_m", "complicated_hysteresis_m", "contact_t_score", "outlier_mahalanobis_sq")
        for name in positive:
            if not getattr(self, name) > 0:
                raise DataError(f"cleaning config: {name} = {getattr(self, name)} must be > 0")
        if self.contact_window_samples < 3 or self.n_samples < 2 or self.contact_confirm_samples < 1:
            raise DataError("cleaning config: contact_window_samples >= 3, contact_confirm_samples >= 1, n_samples >= 2")


@dataclass
class Attempt:
    """One down+up attempt of one recording; indices are into that recording's samples."""

    key: str  # recording key, "subject3_banana/5.csv"
    index: int  # attempt number within the recording (segmentation order)
    start: int  # the peak before the descent
    trough: int
    end: int  # the peak after the ascent (or the last sample)
    reason: str | None = None  # None while kept
    impact: int = -1
    first_contact: int = -1
    last_contact: int = -1
    clip_start: int = -1
    clip_end: int = -1
    start_time_s: float = float("nan")  # times of the truncated span
    end_time_s: float = float("nan")
    poses: np.ndarray | None = None  # (n_samples, D) after step 8

    @property
    def id(self) -> str:
        return f"{self.key}#{self.index}"


@dataclass
class CleaningResult:
    demos: DemoSet
    funnel: list[dict]  # [{"step", "count", "dropped"}], in pipeline order
    attempts: list[Attempt]  # every attempt found by step 3, kept or not
    precision: float | None = None
    recall: float | None = None
    seconds: float = 0.0

    def summary_line(self) -> str:
        counts = [str(s["count"]) for s in self.funnel]
        return f"{counts[0]} recordings \u2192 " + " \u2192 ".join(counts[1:]) + " attempts"


# --- step 3/4 helpers: hysteresis turning points ---------------------------------------------

def turning_points(height: np.ndarray, hysteresis: float) -> list[tuple[int, int]]:
    """Alternating extremes of a 1-D signal, starting on the way up.

    Returns [(index, +1 peak / -1 trough), ...]. A turn is counted once the
    signal has moved back by more than `hysteresis` from the running extreme;
    the final running extreme is included.
    """
    h = np.asarray(height, dtype=np.float64).tolist()  # plain floats: this loop is the hot spot
    if not h:
        return []
    out: list[tuple[int, int]] = []
    going_up = True
    ext, ext_i = h[0], 0
    for i, z in enumerate(h):
        if going_up:
            if z > ext:
                ext, ext_i = z, i
            elif z < ext - hysteresis:
                out.append((ext_i, 1))
                going_up, ext, ext_i = False, z, i
        else:
            if z < ext:
                ext, ext_i = z, i
            elif z > ext + hysteresis:
                out.append((ext_i, -1))
                going_up, ext, ext_i = True, z, i
    out.append((ext_i, 1 if going_up else -1))
    return out


def split_attempts(height: np.ndarray, hysteresis: float, lift_m: float, descent_m: float,
                   from_start: bool = False) -> list[tuple[int, int, int]]:
    """(start peak, trough, end peak) of every descent below `descent_m` followed by an ascent.

    Segmentation starts at the first sample above `lift_m` (the still start and
    the first lift are not attempts) unless `from_start`.
    """
    h = np.asarray(height, dtype=np.float64)
    if from_start:
        i0 = 0
    else:
        above = np.nonzero(h > lift_m)[0]
        if above.size == 0:
            return []
        i0 = int(above[0])
    pts = [(i + i0, kind) for i, kind in turning_points(h[i0:], hysteresis)]
    attempts = []
    for k in range(1, len(pts) - 1):
        i, kind = pts[k]
        if kind == -1 and h[i] < descent_m:
            attempts.append((pts[k - 1][0], i, pts[k + 1][0]))
    return attempts


def lateral_travel(lateral: np.ndarray, height: np.ndarray, lift_m: float) -> float:
    """Sideways displacement from the lowest point to the highest point after it (plate -> mouth)."""
    above = np.nonzero(height > lift_m)[0]
    i0 = int(above[0]) if above.size else 0
    low = i0 + int(np.argmin(height[i0:]))
    high = low + int(np.argmax(height[low:]))
    return float(lateral[high] - lateral[low])


# --- step 5 helpers: contact from a running linear model -------------------------------------

def first_sustained_exceedance(signal: np.ndarray, window: int, t_score: float, confirm: int,
                               noise_floor: float, gap: int = 0) -> int:
    """First index i where samples i..i+confirm-1 all rise above a line fitted to an earlier window.

    The window is the `window` samples ending `gap` samples before i. The score
    of a sample is its residual against that least-squares line divided by the
    line's prediction standard error (residual std, floored at `noise_floor`,
    times the usual leverage factor for extrapolating). The gap keeps the
    window contact-free while a slow force ramp builds up (a window right
    behind i would learn the ramp and never fire); only the first crossing
    matters, so the window is always contact-free when it fires. Vectorised
    with cumulative sums. -1 if none.
    """
    f = np.asarray(signal, dtype=np.float64)
    n = f.size
    w = int(window)
    g = int(gap)
    if n < w + g + confirm:
        return -1
    # Robust white-noise level of the whole signal (MAD of first differences): a window that happens
    # to be quiet must not make ordinary sensor noise look like contact.
    d = np.diff(f)
    noise_floor = max(noise_floor, float(np.median(np.abs(d - np.median(d)))) / (0.6745 * np.sqrt(2.0)))
    f = f - f.mean()  # conditioning of the sums below
    j = np.arange(n, dtype=np.float64)
    c1 = np.concatenate([[0.0], np.cumsum(f)])
    cj = np.concatenate([[0.0], np.cumsum(j * f)])
    c2 = np.concatenate([[0.0], np.cumsum(f * f)])
    i = np.arange(w + g, n - confirm + 1)  # candidate onsets; window is [i - g - w, i - g)
    lo, hi = i - g - w, i - g
    sf = c1[hi] - c1[lo]
    sff = c2[hi] - c2[lo]
    sxf = (cj[hi] - cj[lo]) - lo * sf  # x = 0..w-1 inside the window
    sx = w * (w - 1) / 2.0
    sxx_c = w * (w * w - 1) / 12.0  # sum (x - mean x)^2
    slope = (sxf - sx * sf / w) / sxx_c
    icpt = (sf - slope * sx) / w
    sse = np.maximum(sff - icpt * sf - slope * sxf, 0.0)
    s = np.maximum(np.sqrt(sse / (w - 2)), noise_floor)
    ok = np.ones(i.size, dtype=bool)
    for k in range(confirm):
        x0 = w + g + k
        se = s * np.sqrt(1.0 + 1.0 / w + (x0 - (w - 1) / 2.0) ** 2 / sxx_c)
        ok &= (f[i + k] - (icpt + slope * x0)) / se > t_score
    hit = np.nonzero(ok)[0]
    return int(i[hit[0]]) if hit.size else -1


def detect_contact(force: np.ndarray, cfg: CleaningConfig) -> tuple[int, int, int]:
    """(impact, first contact, last contact) indices into `force`; contact indices -1 if undetected."""
    args = (cfg.contact_window_samples, cfg.contact_t_score, cfg.contact_confirm_samples,
            cfg.force_noise_floor_n, cfg.contact_gap_samples)
    impact = int(np.argmax(force))
    first = first_sustained_exceedance(force, *args)
    back = first_sustained_exceedance(force[::-1], *args)
    last = force.size - 1 - back if back >= 0 else -1
    return impact, first, last


def contact_ok(impact: int, first: int, last: int, min_samples: int, measured: np.ndarray | None = None) -> bool:
    """Contact found, around the impact, and at least min_samples force-sensor samples long.

    `measured` marks the rows where the force sensor really sampled (rows from
    the pose stream only carry interpolated wrenches and do not count).
    """
    if not (first >= 0 and last >= 0 and first <= impact <= last):
        return False
    n = last - first + 1 if measured is None else int(np.count_nonzero(measured[first:last + 1]))
    return n >= min_samples


# --- step 6/7/8 helpers ------------------------------------------------------------------------

def truncation_bounds(height: np.ndarray, first_contact: int, start_above_m: float, end_above_m: float) -> tuple[int, int]:
    """[start, end] (inclusive) of the part of an attempt worth modelling."""
    h = np.asarray(height, dtype=np.float64)
    too_high = np.nonzero(h[:first_contact] > h[first_contact] + start_above_m)[0]
    start = int(too_high[-1]) + 1 if too_high.size else 0
    low = int(np.argmin(h))
    risen = np.nonzero(h[low:] > h[low] + end_above_m)[0]
    end = low + int(risen[0]) - 1 if risen.size else h.size - 1
    return start, end


def mahalanobis_inliers(features: np.ndarray, threshold_sq: float, max_iterations: int = 100) -> np.ndarray:
    """Boolean inlier mask: repeat 'inliers = d^2 <= threshold against the inliers' mean/cov' until stable.

    Starts from the half of the points nearest the coordinate-wise median, not
    from all points: a handful of outliers in the same direction would
    otherwise inflate the first covariance enough to hide themselves.
    """
    x = np.asarray(features, dtype=np.float64)
    n, k = x.shape
    if n <= 2 * (k + 1):
        return np.ones(n, dtype=bool)  # too few points to estimate a covariance: keep everything
    near = np.linalg.norm(x - np.median(x, axis=0), axis=1)
    inl = near <= np.quantile(near, 0.5)
    for _ in range(max_iterations):
        mu = x[inl].mean(axis=0)
        cov = np.cov(x[inl], rowvar=False).reshape(x.shape[1], x.shape[1])
        d = x - mu
        d2 = np.einsum("ni,ij,nj->n", d, np.linalg.pinv(cov), d)
        new = d2 <= threshold_sq
        if new.sum() <= k + 1 or np.array_equal(new, inl):
            break
        inl = new
    return inl


def resample(time_s: np.ndarray, values: np.ndarray, n_samples: int, kinds: tuple[str, ...]) -> np.ndarray:
    """Linear resampling of (n, D) values onto n_samples evenly spaced times; quaternions renormalised."""
    t = np.asarray(time_s, dtype=np.float64)
    u = (t - t[0]) / (t[-1] - t[0])
    grid = np.linspace(0.0, 1.0, n_samples)
    out = np.stack([np.interp(grid, u, values[:, d]) for d in range(values.shape[1])], axis=1)
    q = [d for d, k in enumerate(kinds) if k == "quaternion"]
    if q:
        out[:, q] = quat_normalize(out[:, q])
    return out


# --- the pipeline ------------------------------------------------------------------------------

def _track(rec: Recording) -> np.ndarray:
    """Step 1 for one recording: (n, 7) tip poses in the robot-style frame."""
    pose = rec.tip_pose()
    # One hemisphere per recording, anchored on the reference so recordings agree with each other.
    pose[:, 3:7] = canonical_hemisphere(pose[:, 3:7], REFERENCE_FORK_QUAT)
    return pose


def _drop(attempts: list[Attempt], reason: str, predicate) -> None:
    for a in attempts:
        if a.reason is None and predicate(a):
            a.reason = reason


def _kept(attempts: list[Attempt]) -> list[Attempt]:
    return [a for a in attempts if a.reason is None]


def clean_recordings(recordings: list[Recording], config: CleaningConfig | None = None,
                     truth: dict | None = None, source: str = "") -> CleaningResult:
    """Run steps 1-9 on recordings already in memory; see the module docstring."""
    cfg = config or CleaningConfig()
    t0 = time.perf_counter()
    if not recordings:
        raise DataError(f"{source or 'cleaning'}: no recordings")
    kinds = FORK_POSE_KINDS
    tracks = {r.key: _track(r) for r in recordings}
    by_key = {r.key: r for r in recordings}
    funnel: list[dict] = []

    def record(step: str, count: int) -> None:
        prev = funnel[-1]["count"] if funnel and step not in ("attempts",) else count
        funnel.append({"step": step, "count": count, "dropped": max(prev - count, 0)})

    record("recordings", len(recordings))

    # Step 2: sideways direction of plate -> mouth travel, against the majority.
    travel = {k: lateral_travel(p[:, cfg.lateral_dim], p[:, cfg.height_dim], cfg.lift_m) for k, p in tracks.items()}
    signs = np.sign([v for v in travel.values() if abs(v) > cfg.min_travel_m])
    majority = 1.0 if signs.sum() >= 0 else -1.0
    wrong_way = {k for k, v in travel.items() if abs(v) > cfg.min_travel_m and np.sign(v) != majority}
    record("right_to_left", len(recordings) - len(wrong_way))

    # Step 3: attempts of every recording (wrong-way ones too, so their attempts carry a reason).
    attempts: list[Attempt] = []
    for key, pose in tracks.items():
        h = pose[:, cfg.height_dim]
        for idx, (s, tr, e) in enumerate(split_attempts(h, cfg.turn_hysteresis_m, cfg.lift_m, cfg.descent_m)):
            attempts.append(Attempt(key, idx, s, tr, e, reason=REASON_LEFT_TO_RIGHT if key in wrong_way else None))
    record("attempts", len(_kept(attempts)))

    # Step 4.
    _drop(attempts, REASON_REACQUISITION, lambda a: tracks[a.key][a.start, cfg.height_dim] < cfg.lift_m)
    record("not_reacquisition", len(_kept(attempts)))
    _drop(attempts, REASON_COMPLICATED, lambda a: len(split_attempts(
        tracks[a.key][a.start:a.end + 1, cfg.height_dim], cfg.complicated_hysteresis_m,
        cfg.lift_m, cfg.descent_m, from_start=True)) > 1)
    record("not_complicated", len(_kept(attempts)))

    # Steps 5-6 (and 8's resampling, which needs nothing but the attempt itself).
    for a in _kept(attempts):
        rec, pose = by_key[a.key], tracks[a.key]
        span = slice(a.start, a.end + 1)
        impact, first, last = detect_contact(rec.wrench[span, cfg.force_dim], cfg)
        a.impact, a.first_contact, a.last_contact = (a.start + i if i >= 0 else -1 for i in (impact, first, last))
        if not contact_ok(impact, first, last, cfg.min_contact_samples, rec.wrench_measured[span]):
            a.reason = REASON_NO_IMPACT
            continue
        s, e = truncation_bounds(pose[span, cfg.height_dim], first, cfg.start_above_contact_m, cfg.end_above_lowest_m)
        a.clip_start, a.clip_end = a.start + s, a.start + e
        if a.clip_end - a.clip_start < 1:
            a.reason = REASON_TRUNCATED_AWAY
            continue
        clip = slice(a.clip_start, a.clip_end + 1)
        a.start_time_s, a.end_time_s = float(rec.time_s[a.clip_start]), float(rec.time_s[a.clip_end])
        a.poses = _aligned(rec.time_s[clip], pose[clip], a.impact - a.clip_start, cfg, kinds)
    record("with_impact", len([a for a in attempts if a.reason is None]))

    # Step 7.
    kept = _kept(attempts)
    if kept:
        q_slice = [d for d, k in enumerate(kinds) if k == "quaternion"]
        mean_q = quat_normalize(np.stack([a.poses[:, q_slice].mean(axis=0) for a in kept]))
        inl = mahalanobis_inliers(mean_q, cfg.outlier_mahalanobis_sq, cfg.outlier_max_iterations)
        for a, ok in zip(kept, inl):
            if not ok:
                a.reason = REASON_ORIENTATION_OUTLIER
    kept = _kept(attempts)
    record("orientation_inliers", len(kept))
    if not kept:
        raise DataError(f"{source or 'cleaning'}: no attempt survived cleaning (funnel {[s['count'] for s in funnel]})")
    record("final", len(kept))

    precision = recall = None
    meta: dict = {}
    if truth is not None:
        precision, recall = score_against_truth(attempts, truth)
        rec_truth = truth.get("recordings", {})
        meta["style_truth"] = [rec_truth.get(a.key, {}).get("style") for a in kept]
        meta["precision"], meta["recall"] = precision, recall
    seconds = time.perf_counter() - t0
    meta.update({"funnel": funnel, "cleaning_config": asdict(cfg), "source": str(source),
                 "cleaning_seconds": seconds})
    demos = DemoSet.from_poses(
        np.stack([a.poses for a in kept]), np.linspace(0.0, 1.0, cfg.n_samples),
        FORK_POSE_NAMES, kinds, [a.id for a in kept], meta=meta, quat_ratio=cfg.quat_ratio,
    )
    return CleaningResult(demos, funnel, attempts, precision, recall, seconds)


def _aligned(time_s: np.ndarray, pose: np.ndarray, impact: int, cfg: CleaningConfig, kinds) -> np.ndarray:
    """Step 8: translate (X/Y at the anchor sample, lowest height at 0), then resample."""
    pos_dims = [d for d, k in enumerate(kinds) if k == "position"]
    horizontal = [d for d in pos_dims if d != cfg.height_dim]
    low = int(np.argmin(pose[:, cfg.height_dim]))
    anchor = impact if cfg.xy_anchor == "max_force" else low
    shifted = pose.copy()
    shifted[:, horizontal] -= pose[anchor, horizontal]
    shifted[:, cfg.height_dim] -= pose[low, cfg.height_dim]
    return resample(time_s, shifted, cfg.n_samples, kinds)


def score_against_truth(attempts: list[Attempt], truth: dict) -> tuple[float, float]:
    """Precision and recall of the kept attempts against a synthetic truth file.

    A kept attempt matches a true attempt of the same recording whose true
    impact time lies inside the kept (truncated) span.
    precision = kept attempts matching a should-survive attempt / kept;
    recall = should-survive attempts matched by a kept one / should-survive.
    """
    rec_truth = truth.get("recordings", {})
    kept = _kept(attempts)
    found: set[tuple[str, int]] = set()
    good = 0
    for a in kept:
        hit = False
        for j, ta in enumerate(rec_truth.get(a.key, {}).get("attempts", [])):
            if ta["survive"] and a.start_time_s <= ta["impact_s"] <= a.end_time_s:
                found.add((a.key, j))
                hit = True
        good += hit
    should = sum(ta["survive"] for r in rec_truth.values() for ta in r.get("attempts", []))
    precision = good / len(kept) if kept else 0.0
    recall = len(found) / should if should else 1.0
    return precision, recall


def load_truth(raw_dir: str | Path) -> dict | None:
    path = Path(raw_dir) / TRUTH_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: unreadable truth file ({e})") from None


def clean_dataset(raw_dir: str | Path, config: CleaningConfig | None = None, food: str = "banana") -> CleaningResult:
    """Read every `subjectK_<food>/N.csv` under raw_dir and clean it; scores against truth.json if present."""
    t0 = time.perf_counter()
    recordings = read_dataset(raw_dir, food)
    result = clean_recordings(recordings, config, load_truth(raw_dir), source=str(raw_dir))
    result.seconds = time.perf_counter() - t0
    result.demos.meta["cleaning_seconds"] = result.seconds
    return result
