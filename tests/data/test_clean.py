import json

import numpy as np
import pytest

from curvvae.data.clean import (
    CleaningConfig, REASON_COMPLICATED, REASON_LEFT_TO_RIGHT, REASON_NO_IMPACT,
    REASON_REACQUISITION, contact_ok, detect_contact, load_truth, mahalanobis_inliers, resample,
    split_attempts, truncation_bounds,
)
from curvvae.data.demos import DataError, DemoSet

CFG = CleaningConfig()


def _path(*knots_m, n=40):
    """Piecewise-linear height profile through the knots."""
    return np.concatenate([np.linspace(a, b, n, endpoint=False) for a, b in zip(knots_m, knots_m[1:])] + [[knots_m[-1]]])


def _split(h, hyst=CFG.turn_hysteresis_m, **kw):
    return split_attempts(h, hyst, CFG.lift_m, CFG.descent_m, **kw)


def test_segmentation_counts_each_descent_below_descent_height_once():
    h = _path(0.02, 0.2, 0.003, 0.12, 0.002, 0.35, 0.15)
    assert len(_split(h)) == 2  # the final return to 0.15 m is not an attempt


def test_segmentation_ignores_motion_before_the_first_lift_and_shallow_dips():
    h = _path(0.04, 0.01, 0.04, 0.2, 0.1, 0.2, 0.003, 0.3)  # dip below lift before, dip to 0.1 m after
    atts = _split(h)
    assert len(atts) == 1 and h[atts[0][1]] < 0.01


def test_wiggle_splits_under_fine_hysteresis_but_not_coarse():
    h = _path(0.2, 0.05, 0.058, 0.003, 0.3)  # 8 mm back-off on the way down
    assert len(_split(h)) == 1
    s, _, e = _split(h)[0]
    assert len(_split(h[s:e + 1], CFG.complicated_hysteresis_m, from_start=True)) == 2


def test_reacquisition_attempt_starts_below_lift_height():
    h = _path(0.2, 0.003, 0.035, 0.002, 0.3)
    atts = _split(h)
    assert len(atts) == 2
    assert h[atts[0][0]] > CFG.lift_m and h[atts[1][0]] < CFG.lift_m


def _force(n=400, onset=150, table=170, release=220, noise=0.03, seed=0):
    rng = np.random.default_rng(seed)
    f = 0.2 + 0.001 * np.arange(n) + rng.normal(0, noise, n)  # drifting baseline
    f[onset:table] += np.linspace(0, 1.0, table - onset)  # slow food ramp
    f[table] += 6.0
    f[table:release] += 0.8
    return f


def test_contact_is_found_from_first_food_to_last_table_contact():
    impact, first, last = detect_contact(_force(), CFG)
    assert impact == 170
    assert 150 <= first <= 156 and 218 <= last <= 221
    assert contact_ok(impact, first, last, CFG.min_contact_samples)


def test_no_spike_or_a_brief_tap_is_no_impact():
    assert not contact_ok(*detect_contact(np.random.default_rng(1).normal(0.2, 0.03, 400), CFG), CFG.min_contact_samples)
    tap = np.random.default_rng(2).normal(0.2, 0.03, 400)
    tap[200:205] += 3.0
    impact, first, last = detect_contact(tap, CFG)
    assert last - first + 1 == 5 and not contact_ok(impact, first, last, CFG.min_contact_samples)


def test_truncation_heights():
    h = _path(0.2, 0.012, 0.002, 0.1, n=100)
    first = int(np.nonzero(h <= 0.012 + 1e-12)[0][0])
    s, e = truncation_bounds(h, first, CFG.start_above_contact_m, CFG.end_above_lowest_m)
    assert h[s] <= h[first] + 0.01 < h[s - 1]
    low = h.min()
    assert h[e] <= low + 0.04 < h[e + 1]


def test_orientation_outliers_are_dropped_until_stable():
    rng = np.random.default_rng(5)
    x = rng.normal(0, 1, (200, 4))
    x[:3] += 12.0
    inl = mahalanobis_inliers(x, 25.0)
    assert not inl[:3].any() and inl[3:].mean() > 0.98


def test_resample_renormalises_quaternions_and_keeps_endpoints():
    t = np.array([0.0, 1.0, 3.0])
    v = np.array([[0.0, 1, 0, 0, 0], [1.0, 0, 1, 0, 0], [3.0, 0, 0, 1, 0]])
    out = resample(t, v, 7, ("position",) + ("quaternion",) * 4)
    np.testing.assert_allclose(out[[0, -1]], [[0, 1, 0, 0, 0], [3, 0, 0, 1, 0]])
    np.testing.assert_allclose(np.linalg.norm(out[:, 1:], axis=1), 1.0)


def test_every_planted_case_is_dropped_for_its_reason(small_clean, small_raw):
    truth = load_truth(small_raw)
    seen, agree = set(), 0
    kept = {a.id for a in small_clean.attempts if a.reason is None}
    for a in small_clean.attempts:
        true_atts = truth["recordings"][a.key]["attempts"]
        # The true attempt whose impact lies in this attempt's segment.
        t = small_clean_time(small_raw, a)
        match = [ta for ta in true_atts if t[0] <= ta["impact_s"] <= t[1]]
        assert len(match) == 1, a.id
        agree += a.reason == match[0]["reason"]
        seen.add(a.reason)
    assert agree >= 0.95 * len(small_clean.attempts)
    assert {REASON_LEFT_TO_RIGHT, REASON_REACQUISITION, REASON_COMPLICATED, REASON_NO_IMPACT} <= seen
    assert len(kept) == len(small_clean.demos.ids)


_TIMES = {}


def small_clean_time(raw, a):
    if a.key not in _TIMES:
        from curvvae.data.raw import read_recording
        _TIMES[a.key] = read_recording(raw / a.key).time_s
    ts = _TIMES[a.key]
    return ts[a.start], ts[a.end]


def test_aligned_attempts_have_max_force_at_xy_origin_and_lowest_point_at_zero(small_clean):
    by_id = {a.id: a for a in small_clean.attempts}
    demos = small_clean.demos
    assert demos.poses.shape[1:] == (64, 7)
    np.testing.assert_allclose(demos.t, np.linspace(0, 1, 64))
    from pathlib import Path
    for i, id_ in enumerate(demos.ids[:15]):
        a = by_id[id_]
        assert -1e-9 <= demos.poses[i, :, 2].min() < 1e-3
        from curvvae.data.raw import read_recording
        ts = read_recording(Path(demos.meta["source"]) / a.key).time_s
        u = (ts[a.impact] - ts[a.clip_start]) / (ts[a.clip_end] - ts[a.clip_start])
        xy = [np.interp(u, demos.t, demos.poses[i, :, d]) for d in (0, 1)]
        assert np.hypot(*xy) < 1e-3


def test_default_set_cleans_like_the_paper_with_high_precision_and_recall(default_clean):
    r = default_clean
    counts = [s["count"] for s in r.funnel]
    assert 230 <= counts[0] <= 250 and 130 <= counts[-1] <= 175
    assert r.precision >= 0.95 and r.recall >= 0.95
    assert r.seconds < 10.0
    meta = r.demos.meta
    json.dumps(meta)  # JSON-serialisable
    assert len(meta["style_truth"]) == len(r.demos.ids) and all(len(s) == 3 for s in meta["style_truth"])
    assert meta["funnel"] == r.funnel and meta["cleaning_config"]["n_samples"] == 64
    assert all("#" in i and i.startswith("subject") for i in r.demos.ids)
    var = r.demos.poses.reshape(-1, 7).var(0)
    # positions spread like the authors' model of the real data decodes them (x, y, z: 3.4e-6, 1.0e-5,
    # 4.8e-5 m^2 over prior latents; docs/reproduction.md) ...
    ratio = var[:3] / np.array([3.4e-6, 1.0e-5, 4.8e-5])
    assert np.all((ratio > 0.5) & (ratio < 3.0)), ratio
    # ... and orientations like the real data: the authors' s = 5.599 is 1/sqrt of the largest variance of
    # the seven dimensions (a quaternion component's, 0.0319)
    assert 1.0 / np.sqrt(var.max()) == pytest.approx(5.599, rel=0.12) and var.argmax() >= 3


def test_clean_set_saves_and_loads_with_its_funnel(small_clean, tmp_path):
    small_clean.demos.save(tmp_path / "c.npz")
    back = DemoSet.load(tmp_path / "c.npz")
    assert back.ids == small_clean.demos.ids and back.meta["funnel"] == small_clean.funnel


def test_bad_config_is_rejected():
    with pytest.raises(DataError, match="xy_anchor"):
        CleaningConfig(xy_anchor="middle")
