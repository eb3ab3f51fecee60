import json

import numpy as np

from curvvae.data.clean import REASONS, TRUTH_FILE
from curvvae.data.raw import read_dataset
from curvvae.data.synth import synthesize
from curvvae.fork import tilt_deg as fork_tilt_deg


def _files(d):
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_same_seed_writes_identical_files_and_other_seed_does_not(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for d, seed in ((a, 5), (b, 5), (c, 6)):
        synthesize(d, subjects=2, seed=seed)
    assert _files(a) == _files(b)
    assert _files(a) != _files(c)


def test_recordings_are_in_the_raw_format_at_motion_capture_rate(small_raw):
    recs = read_dataset(small_raw)
    assert len(recs) > 60
    for r in recs[:5]:
        dt = np.diff(r.time_s)
        assert np.all(dt >= 0) and np.median(dt[dt > 0]) <= 1 / 100
        assert r.wrench.shape == (r.time_s.size, 6) and r.marker_pos_m.shape == (r.time_s.size, 3)


def test_reader_recovers_the_generated_robot_frame(small_raw):
    """synth (robot frame) -> raw marker/Y-up/Euler -> read + step 1: the tip touches the plate at each impact."""
    truth = json.loads((small_raw / TRUTH_FILE).read_text())
    for rec in read_dataset(small_raw)[:20]:
        pose = rec.tip_pose()
        for att in truth["recordings"][rec.key]["attempts"]:
            i = int(np.argmin(np.abs(rec.time_s - att["impact_s"])))
            assert -0.001 < pose[i, 2] < 0.005  # plate height, table at Z = 0
            # Start tilt of the tines as recorded in the truth, measured on the read-back orientation.
            j = int(np.argmin(np.abs(rec.time_s - att["start_s"])))
            assert abs(fork_tilt_deg(pose[j, 3:]) - att["start_tilt_deg"]) < 1.0


def test_truth_file_describes_every_recording_and_attempt(small_raw):
    truth = json.loads((small_raw / TRUTH_FILE).read_text())
    recs = read_dataset(small_raw)
    assert set(truth["recordings"]) == {r.key for r in recs}
    for entry in truth["recordings"].values():
        assert len(entry["style"]) == 3 and all(-1 <= s <= 1 for s in entry["style"])
        for att in entry["attempts"]:
            assert att["start_s"] < att["impact_s"] < att["end_s"]
            assert att["survive"] == (att["reason"] is None)
            assert att["reason"] is None or att["reason"] in REASONS


def test_default_set_size_and_planted_cases(tmp_path):
    summary = synthesize(tmp_path, subjects=12, seed=0)
    assert 230 <= summary["recordings"] <= 250
    assert len(summary["left_to_right_subjects"]) == 1
    for reason in ("left_to_right", "reacquisition", "complicated", "no_impact", "orientation_outlier"):
        assert summary["reasons"].get(reason, 0) >= 3, reason
    truth = json.loads((tmp_path / TRUTH_FILE).read_text())
    tilts = [a["start_tilt_deg"] for r in truth["recordings"].values() for a in r["attempts"] if a["survive"]]
    # like the authors' model of the real data (median 24 deg), with a tail of steep starts: 30 and 45 degree
    # starts are inside the data, 60 a few degrees beyond its steepest
    assert 20 < np.median(tilts) < 30 and min(tilts) < 20 and 50 < max(tilts) < 60
