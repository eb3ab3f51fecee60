import math

import numpy as np
import pytest

from curvvae.data.raw import (
    COLUMNS, HEADER, RawDataError, marker_to_tip_pose, read_dataset, read_recording, tip_pose_to_marker,
    write_recording,
)
from curvvae.data.geometry import quat_normalize, rotate, quat_angle

ROW = "0.0,0,0,1,0,0,0,0.1,0.2,0.3,0.1,0.2,0.3"


def _csv(tmp_path, body: str, name: str = "1.csv", header: str = HEADER):
    p = tmp_path / name
    p.write_text(header + "\n" + body)
    return p


def test_identity_marker_gives_prongs_down_tip_below_marker_in_z_up_frame():
    tip, q = marker_to_tip_pose(np.array([0.1, 0.3, 0.2]), np.zeros(3))
    # Y-up (0.1, 0.3, 0.2) -> Z-up (0.1, -0.2, 0.3); the fork points down, tip 0.274 m lower.
    np.testing.assert_allclose(tip, [0.1, -0.2, 0.3 - 0.274], atol=1e-12)
    np.testing.assert_allclose(rotate(q, [0, 0, 1]), [0, 0, -1], atol=1e-12)


def test_tip_pose_to_marker_inverts_the_conversion():
    rng = np.random.default_rng(3)
    tip = rng.uniform(-0.5, 0.5, (100, 3))
    q = quat_normalize(np.array([-0.05, 0.37, -0.89, -0.02]) + rng.normal(0, 0.2, (100, 4)))
    marker, euler = tip_pose_to_marker(tip, q)
    tip2, q2 = marker_to_tip_pose(marker, euler)
    np.testing.assert_allclose(tip2, tip, atol=1e-12)
    np.testing.assert_allclose(quat_angle(q2, q), 0.0, atol=1e-6)


def test_written_recording_reads_back_to_the_same_tip_pose(tmp_path):
    rng = np.random.default_rng(4)
    n = 50
    tip = rng.uniform(-0.3, 0.3, (n, 3))
    q = quat_normalize(np.array([-0.05, 0.37, -0.89, -0.02]) + rng.normal(0, 0.1, (n, 4)))
    marker, euler = tip_pose_to_marker(tip, q)
    write_recording(tmp_path / "1.csv", np.arange(n) / 120.0, rng.normal(size=(n, 6)), marker, euler)
    pose = read_recording(tmp_path / "1.csv").tip_pose()
    np.testing.assert_allclose(pose[:, :3], tip, atol=2e-6)
    assert np.max(quat_angle(pose[:, 3:], q)) < 1e-5


def test_header_with_spaces_after_commas_is_accepted(tmp_path):
    rec = read_recording(_csv(tmp_path, ROW + "\n", header=", ".join(COLUMNS)))
    assert rec.time_s.shape == (1,)
    np.testing.assert_allclose(rec.marker_pos_m[0], [0.1, 0.2, 0.3])


@pytest.mark.parametrize("body, header, line, words", [
    (ROW + "\n", HEADER.replace(",P_y(m)", ""), 1, "missing column"),
    (ROW + "\n0.1,0,0,abc,0,0,0,0.1,0.2,0.3,0.1,0.2,0.3\n", HEADER, 3, "not a number"),
    ("", HEADER, None, "no data rows"),
    (ROW + "\n0.2" + ROW[3:] + "\n0.1" + ROW[3:] + "\n", HEADER, 4, "backwards"),
    (ROW + "\n0.1,0,0,1,0,0,0,0.1,nan,0.3,0.1,0.2,0.3\n", HEADER, 3, "NaN"),
    ("0.0,,,,,,,,,,,,\n", HEADER, 2, "no values"),
])
def test_reader_errors_name_the_file_and_the_line(tmp_path, body, header, line, words):
    p = _csv(tmp_path, body, header=header)
    with pytest.raises(RawDataError) as err:
        read_recording(p)
    msg = str(err.value)
    assert str(p) in msg and words in msg
    if line is not None:
        assert f"line {line}:" in msg


def test_partial_rows_are_interpolated_onto_one_time_base(tmp_path):
    body = "\n".join([
        "0.00,,,,,,,0.0,0.0,0.0,0,0,0",
        "0.01,1,0,2,0,0,0,,,,,,",
        "0.02,,,,,,,0.2,0.0,0.0,0,0,0.2",
        "0.03,3,0,4,0,0,0,,,,,,",
    ]) + "\n"
    rec = read_recording(_csv(tmp_path, body))
    np.testing.assert_allclose(rec.time_s, [0, 0.01, 0.02, 0.03])
    np.testing.assert_allclose(rec.marker_pos_m[:, 0], [0.0, 0.1, 0.2, 0.2])  # held past the last pose
    np.testing.assert_allclose(rec.euler_zyx_rad[1, 2], 0.1)
    np.testing.assert_allclose(rec.force_z_n, [2, 2, 3, 4])


def test_euler_angles_interpolate_across_the_pi_wrap(tmp_path):
    a = math.pi - 0.05
    body = f"0.0,0,0,0,0,0,0,0,0,0,0,0,{a}\n0.01,1,0,0,0,0,0,,,,,,\n0.02,0,0,0,0,0,0,0,0,0,0,0,{-a}\n"
    rec = read_recording(_csv(tmp_path, body))
    assert abs(abs(rec.euler_zyx_rad[1, 2]) - math.pi) < 1e-9


def test_dataset_sorted_numerically_by_subject_then_trial(tmp_path):
    for s, t in [(10, 1), (2, 10), (2, 2), (1, 3)]:
        (tmp_path / f"subject{s}_banana").mkdir(exist_ok=True)
        _csv(tmp_path / f"subject{s}_banana", ROW + "\n", name=f"{t}.csv")
    (tmp_path / "subject1_apple").mkdir()
    _csv(tmp_path / "subject1_apple", ROW + "\n")
    keys = [r.key for r in read_dataset(tmp_path)]
    assert keys == ["subject1_banana/3.csv", "subject2_banana/2.csv", "subject2_banana/10.csv", "subject10_banana/1.csv"]


def test_folder_without_recordings_is_an_error(tmp_path):
    with pytest.raises(RawDataError, match="no subjectK_banana"):
        read_dataset(tmp_path)
