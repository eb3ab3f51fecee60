"""Synthetic fork demonstrations in exactly the raw dataset's file format, with known truth.

The project's stand-in for the real banana recordings (which cannot be
downloaded here): tests, demos, benchmarks and latent-interpretability checks
all run on it. Each recording is generated in the robot-style frame (X forward,
Y left, Z up, table at Z = 0) as a fork-tip pose plus an axial force, then
converted back to the raw marker / Y-up / ZYX-Euler representation with
`raw.tip_pose_to_marker`, so `raw` + `clean` recover it.

A recording: still start, lift to a comfortable pose, approach to just
above the slice, a slow push through it along a direction between the
vertical and the tines, table impact (F_z spike), a scoop that tips the tines
further from vertical while the fork lifts and slides toward the mouth's side,
travel to the mouth, hold, partial return.

The fork is the dataset's (`raw`: centre line +z, tines bent 0.4 rad toward
+y). Style: a 3-vector s in [-1, 1]^3 (subject habit + per-trial variation)
turning the real data's mean start orientation (REFERENCE_FORK_QUAT: centre
line 6 deg off vertical, tines 24 deg off it):
  s[0] rotation of the fork about the vertical              (50 deg * s0)
  s[1] handle toward/away: about the horizontal axis across (13 deg * s1 + 21 deg * max(s1, 0)^2)
       the tines' heading, so the tines start 13..56 deg off vertical (median 24), a long tail of
       steep starts as the paper's 60 deg strategy needs
  s[2] handle left/right: about the tines' heading          (12 deg * s2)
The approach direction, skewer, scoop angle and drag depend nonlinearly on the
tilt (see `_style_pose`). Sizes and timing follow the authors' CurvVAE of the
real data (docs/reproduction.md compares the two).

Planted cases, one per attempt, named by the cleaning step that should drop
them (clean.REASON_*): a left-to-right subject, re-acquisition dips starting
below 5 cm, complicated (hesitating / re-stabbing) attempts, attempts without
a detectable impact (sensor dropout or a < 10-sample tap) and orientation
outliers (fork turned 135-180 deg in the hand, about its centre line). `truth.json`
records all of it.

Deterministic for a given seed. Never touches anything outside out_dir.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .clean import (
    REASON_COMPLICATED,
    REASON_LEFT_TO_RIGHT,
    REASON_NO_IMPACT,
    REASON_ORIENTATION_OUTLIER,
    REASON_REACQUISITION,
    TRUTH_FILE,
)
from .demos import DataError
from .geometry import quat_from_axis_angle, quat_multiply, quat_normalize, quat_slerp, rotate
from .raw import PRONGS_FORK, REFERENCE_FORK_QUAT, Recording, tip_pose_to_marker, write_recording

TRUTH_FORMAT = "curvvae.synth-truth/1"
_DEG = math.pi / 180.0
_EZ = np.array([0.0, 0.0, 1.0])


# Zero-style orientation: the real data's mean; styles turn it.
Q_MEAN = quat_normalize(REFERENCE_FORK_QUAT)
_TINES0 = rotate(Q_MEAN, PRONGS_FORK)
_HEADING0 = np.array([_TINES0[0], _TINES0[1], 0.0]) / math.hypot(_TINES0[0], _TINES0[1])  # where they lean
_ACROSS0 = np.cross(_EZ, _HEADING0)  # horizontal, across that heading: turning about it tilts the tines


@dataclass(frozen=True)
class SynthConfig:
    """Knobs of the generator; defaults give ~240 recordings -> ~150 clean attempts."""

    subjects: int = 12
    seed: int = 0
    food: str = Recording.food
    rate_hz: float = 120.0
    trials_per_subject: tuple[int, int] = (18, 22)  # inclusive range
    left_to_right_subjects: int = 1
    p_double: float = 0.12  # recording with two full attempts
    p_reacquisition: float = 0.10  # recording with a low second dip
    p_complicated: float = 0.07  # per attempt
    p_no_impact: float = 0.27  # per attempt
    p_outlier: float = 0.035  # per attempt
    p_split_streams: float = 0.05  # recording written as separate wrench-only / pose-only rows
    pos_noise_m: float = 5e-5  # motion-capture marker noise (std)
    angle_noise_rad: float = 2e-4  # Euler angle noise (std); x 0.274 m at the tip
    force_noise_n: float = 0.03
    torque_noise_nm: float = 0.002


@dataclass
class _Subject:
    number: int
    habit: np.ndarray  # (3,) style offset
    speed: float  # > 1 = slower
    plate_xy: np.ndarray
    mouth: np.ndarray
    side: float  # +1: plate -> mouth toward +Y (everyone but the left-to-right subject)


@dataclass
class _Contact:
    t_food_s: float
    t_table_s: float
    t_release_s: float
    kind: str  # "normal", "dropout" (sensor saw nothing), "tap" (a few samples)
    food_n: float
    peak_n: float
    scoop_n: float


@dataclass
class _Plan:
    """Keyframes of one recording: min-jerk between consecutive ones."""

    time_s: list[float] = field(default_factory=list)
    pos_m: list[np.ndarray] = field(default_factory=list)
    quat: list[np.ndarray] = field(default_factory=list)
    contacts: list[_Contact] = field(default_factory=list)
    attempts: list[dict] = field(default_factory=list)
    mouth_s: float = math.inf  # the slice is eaten here
    lift_quat: np.ndarray | None = None  # where the last attempt's scoop turns the fork as it lifts

    @property
    def now(self) -> float:
        return self.time_s[-1]

    def key(self, dt_s: float, pos: np.ndarray, quat: np.ndarray) -> float:
        t = (self.time_s[-1] + dt_s) if self.time_s else 0.0
        self.time_s.append(t)
        self.pos_m.append(np.asarray(pos, dtype=np.float64))
        self.quat.append(quat_normalize(quat))
        return t

    def hold(self, dt_s: float) -> float:
        return self.key(dt_s, self.pos_m[-1], self.quat[-1])

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kt = np.asarray(self.time_s)
        k = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
        s = np.clip((t - kt[k]) / (kt[k + 1] - kt[k]), 0.0, 1.0)
        blend = s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s)  # minimum jerk: smooth, monotone per segment
        p = np.stack(self.pos_m)
        q = np.stack(self.quat)
        pos = p[k] + (p[k + 1] - p[k]) * blend[:, None]
        return pos, quat_slerp(q[k], q[k + 1], blend)


def _min_jerk_time(fraction: float) -> float:
    """The time fraction at which a minimum-jerk move has covered `fraction` of its way (bisection)."""
    lo, hi = 0.0, 1.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if mid ** 3 * (10.0 - 15.0 * mid + 6.0 * mid * mid) < fraction:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _style_pose(style: np.ndarray, side: float) -> dict:
    """Start orientation and the nonlinear couplings of one style vector."""
    s0, s1, s2 = style
    yaw = side * 50.0 * _DEG * s0
    tip_away = (13.0 * s1 + 21.0 * max(s1, 0.0) ** 2) * _DEG  # a long tail of steep tilts
    tip_side = side * 12.0 * _DEG * s2
    q = quat_multiply(quat_from_axis_angle(_EZ, yaw),
                      quat_multiply(quat_from_axis_angle(_ACROSS0, -tip_away),
                                    quat_multiply(quat_from_axis_angle(_HEADING0, tip_side), Q_MEAN)))
    tines = rotate(q, PRONGS_FORK)
    tilt = math.acos(float(np.clip(-tines[2], -1, 1)))
    heading = np.array([tines[0], tines[1], 0.0])
    heading /= max(np.linalg.norm(heading), 1e-9)
    across = np.cross(_EZ, heading)  # turning about +across brings the tines toward vertical
    # The hand pushes partly along the tines: the more they lean, the more the push follows them.
    w = 0.15 + 0.5 * math.sin(tilt)
    approach = (1 - w) * -_EZ + w * tines
    approach /= np.linalg.norm(approach)
    # Pushing in straightens the fork a little; the scoop then tips the tines further from vertical,
    # more so when they started steep, and goes on turning as the fork lifts.
    q_bottom = quat_multiply(quat_from_axis_angle(across, (3.0 + 4.0 * math.cos(tilt)) * _DEG), q)
    scoop_rad = (24.0 + 16.0 * math.cos(tilt) ** 2) * _DEG
    q_scoop = quat_multiply(quat_from_axis_angle(-across, 0.55 * scoop_rad), q_bottom)
    q_lift = quat_multiply(quat_from_axis_angle(-across, 1.3 * scoop_rad), q_bottom)
    drag_m = 0.005 + 0.003 * math.cos(tip_side) * (1.0 + 0.3 * s0 * s1)
    # People drag between the way the tines lean and the mouth's side, further round the more they
    # tipped the fork sideways.
    toward = heading + np.array([0.0, side, 0.0])
    drag_dir = rotate(quat_from_axis_angle(_EZ, 1.2 * tip_side), toward / np.linalg.norm(toward))
    return {"q": q, "approach": approach, "drag_dir": drag_dir, "q_bottom": q_bottom, "q_scoop": q_scoop,
            "q_lift": q_lift, "drag_m": drag_m}


def _attempt(plan: _Plan, rng: np.random.Generator, subj: _Subject, style: np.ndarray, food_xy: np.ndarray,
             start_z: float, defect: str | None, reason: str | None, cfg: SynthConfig) -> dict:
    """Append one attempt (move to its start peak ... end of scoop); returns its truth entry (end filled later).

    Leaves the orientation the fork turns to as it lifts in `plan.lift_quat`.
    """
    sp = _style_pose(style, subj.side)
    q, q_bottom, q_scoop, q_lift = sp["q"], sp["q_bottom"], sp["q_scoop"], sp["q_lift"]
    if defect == REASON_ORIENTATION_OUTLIER:
        # Fork turned over in the hand, about its centre line (tines curving the other way): a different grip.
        turn = quat_from_axis_angle(_EZ, rng.choice([-1.0, 1.0]) * rng.uniform(135, 180) * _DEG)
        q, q_bottom, q_scoop, q_lift = (quat_multiply(v, turn) for v in (q, q_bottom, q_scoop, q_lift))
    spd = subj.speed * rng.uniform(0.88, 1.14)
    food_top = rng.uniform(0.011, 0.016)
    plate_z = rng.uniform(0.0015, 0.003)
    contact = np.r_[food_xy, food_top]
    d = sp["approach"]
    start = contact - d * (start_z - food_top) / -d[2]
    hover_z = food_top + rng.uniform(0.008, 0.013)
    hover = contact - d * (hover_z - food_top) / -d[2]
    t_start = plan.key(rng.uniform(0.6, 1.0) * spd, start, q)  # lift / move to the start peak
    plan.hold(rng.uniform(0.1, 0.4) * spd)
    if defect == REASON_COMPLICATED and rng.random() < 0.5:
        # Hesitation: stop a few cm above the food, back off a few mm, go again.
        z_h = rng.uniform(0.03, min(0.07, start_z - 0.01))
        low = contact - d * (z_h - food_top) / -d[2]
        plan.key(rng.uniform(0.3, 0.5) * spd, low, q)
        plan.key(rng.uniform(0.15, 0.3) * spd, low + np.r_[0, 0, rng.uniform(0.004, 0.012)], q)
        restab = False
    else:
        restab = defect == REASON_COMPLICATED
    plan.key(rng.uniform(0.45, 0.8) * spd, hover, q)  # slows to just above the slice
    # One slow push through the slice to the plate, along the approach: it meets the slice on the way.
    bottom = contact + d * (food_top - plate_z) / -d[2]
    t_hover, push_s = plan.now, rng.uniform(0.55, 0.9) * spd
    t_food = t_hover + push_s * _min_jerk_time((hover_z - food_top) / (hover_z - plate_z))
    t_table = plan.key(push_s, bottom, q_bottom)
    if restab:
        # Re-stab: pull up a few mm inside the slice and push down again.
        plan.key(rng.uniform(0.1, 0.2) * spd, bottom + np.r_[0, 0, rng.uniform(0.004, 0.008)], q_bottom)
        t_table = plan.key(rng.uniform(0.1, 0.2) * spd, bottom, q_bottom)
    scoop_end = bottom + sp["drag_dir"] * sp["drag_m"] + np.r_[0, 0, rng.uniform(0.003, 0.005)]
    t_release = plan.key(rng.uniform(0.12, 0.22) * spd, scoop_end, q_scoop)
    plan.lift_quat = q_lift
    kind = "normal"
    if defect == REASON_NO_IMPACT:
        kind = "tap" if rng.random() < 0.4 else "dropout"
    plan.contacts.append(_Contact(t_food, t_table, t_release, kind, rng.uniform(0.8, 2.5),
                                  rng.uniform(4.0, 12.0), rng.uniform(0.8, 2.0)))
    return {"start_s": t_start, "impact_s": t_table, "first_contact_s": t_food, "last_contact_s": t_release,
            "survive": reason is None, "reason": reason, "defect": defect, "contact": kind,
            "start_tilt_deg": math.degrees(math.acos(float(np.clip(-rotate(q, PRONGS_FORK)[2], -1.0, 1.0)))),
            "style": [float(v) for v in style]}


def _recording_plan(rng: np.random.Generator, subj: _Subject, style: np.ndarray, left_to_right: bool,
                    cfg: SynthConfig) -> _Plan:
    """Whole recording: structure (single / double / re-acquisition) and one defect per attempt."""
    plan = _Plan()
    side = subj.side
    rest = np.r_[subj.plate_xy + np.r_[-0.06, -0.10 * side], rng.uniform(0.03, 0.06)]
    q_rest = quat_multiply(quat_from_axis_angle([1, 0, 0], side * 35 * _DEG), Q_MEAN)
    plan.key(0.0, rest, q_rest)
    plan.hold(rng.uniform(0.6, 1.5))  # still start

    u = rng.random()
    structure = "double" if u < cfg.p_double else ("reacquisition" if u < cfg.p_double + cfg.p_reacquisition else "single")
    n_full = 2 if structure == "double" else 1

    def defect() -> str | None:
        v = rng.random()
        for name, p in ((REASON_COMPLICATED, cfg.p_complicated), (REASON_NO_IMPACT, cfg.p_no_impact),
                        (REASON_ORIENTATION_OUTLIER, cfg.p_outlier)):
            if v < p:
                return name
            v -= p
        return None

    def reason_for(dfct: str | None, base: str | None = None) -> str | None:
        return REASON_LEFT_TO_RIGHT if left_to_right else (base or dfct)

    food_xy = subj.plate_xy + rng.normal(0, 0.01, 2)
    truths = []
    for k in range(n_full):
        start_z = rng.uniform(0.13, 0.22) if k == 0 else rng.uniform(0.08, 0.14)
        dfct = defect()
        # Second try: a nearby slice, a slightly different grip.
        st = style if k == 0 else np.clip(style + rng.normal(0, 0.05, 3), -1, 1)
        truths.append(_attempt(plan, rng, subj, st, food_xy + (0 if k == 0 else rng.normal(0, 0.015, 2)),
                               start_z, dfct, reason_for(dfct), cfg))
        if k > 0:
            truths[k - 1]["end_s"] = truths[k]["start_s"]
    if structure == "reacquisition":
        # Lift just a few cm, then dip again: this second dip starts below lift_m.
        st = np.clip(style + rng.normal(0, 0.05, 3), -1, 1)
        re = _attempt(plan, rng, subj, st, food_xy + rng.normal(0, 0.005, 2), rng.uniform(0.028, 0.042),
                      None, reason_for(None, REASON_REACQUISITION), cfg)
        truths[-1]["end_s"] = re["start_s"]
        truths.append(re)
    # Lift and travel to the mouth (the last attempt's end peak), hold, return part-way.
    lift = plan.pos_m[-1] + np.r_[0.002, side * (0.008 + 0.006 * style[2]), rng.uniform(0.07, 0.11) - plan.pos_m[-1][2]]
    plan.key(rng.uniform(0.4, 0.6) * subj.speed, lift, plan.lift_quat)
    q_mouth = quat_multiply(quat_from_axis_angle([0, 0, 1], side * 50 * _DEG),
                            quat_multiply(quat_from_axis_angle([0, 1, 0], -70 * _DEG), Q_MEAN))
    truths[-1]["end_s"] = plan.key(rng.uniform(1.0, 1.5) * subj.speed, subj.mouth + rng.normal(0, 0.01, 3), q_mouth)
    plan.mouth_s = plan.now
    plan.hold(rng.uniform(0.6, 1.0))
    back = np.r_[subj.plate_xy + np.r_[-0.04, 0.05 * side], rng.uniform(0.14, 0.22)]
    plan.key(rng.uniform(0.8, 1.2) * subj.speed, back, q_rest)
    plan.hold(rng.uniform(0.3, 0.8))
    plan.attempts = truths
    return plan


def _axial_force(plan: _Plan, t: np.ndarray, axis_z: np.ndarray, rng: np.random.Generator,
                 cfg: SynthConfig) -> np.ndarray:
    """(n, 6) wrench: gravity of the fork head along the sensor axis (the centre line, its world z is axis_z),
    contact forces, carried food, noise."""
    n = t.size
    fz = rng.uniform(-0.5, 0.5) + 0.25 * -axis_z + 0.02 * np.sin(2 * np.pi * t / rng.uniform(8, 15))
    lateral = np.zeros(n)
    for c in plan.contacts:
        if c.kind == "dropout":
            continue
        if c.kind == "tap":
            n_tap = rng.integers(3, 7)
            fz += np.where(np.abs(t - c.t_table_s) < n_tap / (2 * cfg.rate_hz), rng.uniform(1.5, 4.0), 0.0)
            continue
        # the tines meet the slice (a step), then push through it (a ramp) to the plate
        ramp = (0.35 + 0.65 * np.clip((t - c.t_food_s) / (c.t_table_s - c.t_food_s), 0, 1)) * (
            (t >= c.t_food_s) & (t < c.t_table_s))
        frac = np.clip((t - c.t_table_s) / (c.t_release_s - c.t_table_s), 0, 1)
        scoop = c.scoop_n * (1 - 0.6 * frac) * ((t >= c.t_table_s) & (t <= c.t_release_s))
        decay = 0.4 * c.scoop_n * np.exp(-np.clip(t - c.t_release_s, 0, None) / 0.012) * (t > c.t_release_s)
        spike = c.peak_n * np.exp(-0.5 * ((t - c.t_table_s) / 0.012) ** 2)
        fz += c.food_n * ramp + scoop + decay + spike
        lateral += 0.4 * (scoop + decay)
    good = [c for c in plan.contacts if c.kind == "normal"]
    if good:  # the slice rides on the fork until it is eaten
        fz += 0.04 * ((t > good[-1].t_release_s) & (t < plan.mouth_s))
    w = np.zeros((n, 6))
    w[:, 0] = 0.7 * lateral + rng.normal(0, cfg.force_noise_n, n)
    w[:, 1] = -0.3 * lateral + rng.normal(0, cfg.force_noise_n, n)
    w[:, 2] = fz + rng.normal(0, cfg.force_noise_n, n)
    w[:, 3] = -0.02 * w[:, 1] + rng.normal(0, cfg.torque_noise_nm, n)
    w[:, 4] = 0.02 * w[:, 0] + rng.normal(0, cfg.torque_noise_nm, n)
    w[:, 5] = rng.normal(0, cfg.torque_noise_nm, n)
    return w


def _write(path: Path, plan: _Plan, rng: np.random.Generator, cfg: SynthConfig, split_streams: bool) -> None:
    dt = 1.0 / cfg.rate_hz
    t_pose = np.arange(0.0, plan.now, dt)
    t_wrench = t_pose + 0.5 * dt if split_streams else t_pose
    pos, quat = plan.evaluate(t_pose)
    marker, euler = tip_pose_to_marker(pos, quat)
    marker = marker + rng.normal(0, cfg.pos_noise_m, marker.shape)
    euler = euler + rng.normal(0, cfg.angle_noise_rad, euler.shape)
    _, quat_w = plan.evaluate(t_wrench) if split_streams else (pos, quat)
    wrench = _axial_force(plan, t_wrench, rotate(quat_w, _EZ)[:, 2], rng, cfg)
    if not split_streams:
        write_recording(path, t_pose, wrench, marker, euler)
        return
    n = t_pose.size
    nan3, nan6 = np.full((n, 3), np.nan), np.full((n, 6), np.nan)
    order = np.argsort(np.r_[t_pose, t_wrench], kind="stable")
    write_recording(path, np.r_[t_pose, t_wrench][order], np.r_[nan6, wrench][order],
                    np.r_[marker, nan3][order], np.r_[euler, nan3][order])


def synthesize(out_dir: str | os.PathLike, subjects: int = 12, seed: int = 0, **overrides) -> dict:
    """Write `subjectK_<food>/N.csv` recordings and truth.json under out_dir; returns a summary dict."""
    cfg = SynthConfig(subjects=subjects, seed=seed, **overrides)
    if cfg.subjects < 1:
        raise DataError(f"synth: subjects = {cfg.subjects}, need at least 1")
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    root = np.random.default_rng(cfg.seed)
    # The wrong-way subject only exists where there is a majority for it to disagree with.
    n_l2r = min(cfg.left_to_right_subjects, max(cfg.subjects - 2, 0) // 2)
    l2r = set(root.choice(np.arange(1, cfg.subjects + 1), size=n_l2r, replace=False).tolist()) if n_l2r else set()
    truth: dict = {"format": TRUTH_FORMAT, "config": {k: v for k, v in cfg.__dict__.items()}, "recordings": {}}
    n_rec = 0
    for number in range(1, cfg.subjects + 1):
        srng = np.random.default_rng([cfg.seed, number])
        side = -1.0 if number in l2r else 1.0
        subj = _Subject(
            number=number,
            habit=srng.uniform(-0.3, 0.3, 3),
            speed=srng.uniform(0.8, 1.25),
            plate_xy=np.array([0.45, 0.0]) + srng.normal(0, 0.02, 2),
            mouth=np.array([0.55, 0.28 * side, 0.33]) + srng.normal(0, 0.02, 3),
            side=side,
        )
        folder = out / f"subject{number}_{cfg.food}"
        folder.mkdir(exist_ok=True)
        n_trials = int(srng.integers(cfg.trials_per_subject[0], cfg.trials_per_subject[1] + 1))
        numbers = np.sort(srng.choice(np.arange(1, n_trials + 3), size=n_trials, replace=False))  # a few gaps
        for trial in numbers.tolist():
            rng = np.random.default_rng([cfg.seed, number, trial])
            style = subj.habit + rng.uniform(-0.7, 0.7, 3)
            plan = _recording_plan(rng, subj, style, number in l2r, cfg)
            key = f"{folder.name}/{trial}.csv"
            _write(out / key, plan, rng, cfg, rng.random() < cfg.p_split_streams)
            truth["recordings"][key] = {
                "subject": number, "trial": trial, "style": style.tolist(), "habit": subj.habit.tolist(),
                "left_to_right": number in l2r, "attempts": plan.attempts,
            }
            n_rec += 1
    tmp = out / (TRUTH_FILE + ".tmp")
    tmp.write_text(json.dumps(truth, indent=1))
    os.replace(tmp, out / TRUTH_FILE)
    attempts = [a for r in truth["recordings"].values() for a in r["attempts"]]
    reasons: dict[str, int] = {}
    for a in attempts:
        reasons[a["reason"] or "survive"] = reasons.get(a["reason"] or "survive", 0) + 1
    return {"out_dir": str(out), "subjects": cfg.subjects, "seed": cfg.seed, "recordings": n_rec,
            "attempts": len(attempts), "should_survive": reasons.get("survive", 0), "reasons": reasons,
            "left_to_right_subjects": sorted(l2r), "seconds": time.perf_counter() - t0}
