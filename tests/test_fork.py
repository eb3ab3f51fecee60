"""Fork geometry: tilt, azimuth and prong line of known orientations; the level axis people keep."""

import math

import numpy as np
import pytest

from curvvae import fork
from curvvae.data.geometry import quat_from_axis_angle, quat_multiply

DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x: fork +z (prongs) points straight down, fork x = world x


def _tilted(pitch_deg, yaw_deg=0.0, roll_about_prongs_deg=0.0):
    """Prongs down, turned about the prongs, tipped forward about world y, then yawed about world z."""
    q = quat_multiply(DOWN, quat_from_axis_angle([0, 0, 1], math.radians(roll_about_prongs_deg)))
    q = quat_multiply(quat_from_axis_angle([0, 1, 0], -math.radians(pitch_deg)), q)
    return quat_multiply(quat_from_axis_angle([0, 0, 1], math.radians(yaw_deg)), q)


@pytest.mark.parametrize("pitch, yaw", [(0.0, 0.0), (30.0, 0.0), (45.0, 20.0), (60.0, -120.0), (170.0, 90.0)])
def test_tilt_and_azimuth_of_a_tipped_fork(pitch, yaw):
    q = _tilted(pitch, yaw)[None]
    assert fork.tilt_deg(q)[0] == pytest.approx(pitch, abs=1e-9)
    if pitch > 0:  # tipping about -y leans the prongs toward +x, then the yaw turns that heading
        assert fork.wrap_deg(fork.azimuth_deg(q)[0] - yaw) == pytest.approx(0.0, abs=1e-9)


def test_the_axis_perpendicular_to_the_tilt_plane_stays_level_and_a_roll_about_the_prongs_tips_it():
    # fork y is world y when prongs are down (DOWN is 180 deg about x: y -> -y, still on the y line)
    for pitch in (10.0, 45.0, 70.0):
        assert fork.prong_line_deg(_tilted(pitch)[None], [0, 1, 0])[0] == pytest.approx(0.0, abs=1e-9)
        # turned 20 deg about the prongs first, the line drops by asin(sin 20 sin pitch)
        tipped = fork.prong_line_deg(_tilted(pitch, roll_about_prongs_deg=20.0)[None], [0, 1, 0])[0]
        want = math.degrees(math.asin(math.sin(math.radians(20.0)) * math.sin(math.radians(pitch))))
        assert abs(tipped) == pytest.approx(want, abs=1e-9)
    # fork x lies in the tilt plane: it drops by the tilt itself
    assert abs(fork.prong_line_deg(_tilted(40.0)[None], [1, 0, 0])[0]) == pytest.approx(40.0, abs=1e-9)


def test_level_axis_recovers_the_axis_a_set_of_orientations_keeps_level():
    rng = np.random.default_rng(3)
    spin = 35.0  # the demonstrators hold the fork turned 35 deg about its prongs from fork x/y
    quats = np.stack([_tilted(p, y, spin) for p, y in zip(rng.uniform(15, 65, 40), rng.uniform(-40, 40, 40))])
    u = fork.level_axis(quats)
    want = np.array([math.sin(math.radians(spin)), math.cos(math.radians(spin)), 0.0])  # fork y turned by -spin
    assert abs(abs(u @ want) - 1.0) < 1e-9 and u[0] >= 0 and u[2] == 0.0
    assert np.abs(fork.prong_line_deg(quats, u)).max() < 1e-6


def test_a_prong_axis_must_be_a_fork_frame_direction_across_the_prongs():
    assert np.allclose(fork.check_axis([2.0, 0.0, 0.0]), [1.0, 0.0, 0.0])
    for bad in ([0, 0, 1], [0, 0, 0], [1, 0, 0.5], [1, np.nan, 0], [1, 0]):
        with pytest.raises(ValueError, match="prong axis"):
            fork.check_axis(bad)


def test_glyph_prongs_end_at_the_tip_plane_and_the_handle_points_away_from_them():
    q = _tilted(30.0)
    segs = fork.fork_glyph(q, np.zeros(3), [0, 1, 0], n_prongs=4)
    assert len(segs) == 2 + 4
    handle = segs[0][1] - segs[0][0]
    prong = fork.prongs(q[None])[0]
    assert handle @ prong < 0 and math.isclose(np.linalg.norm(handle), 0.12)
    ends = np.stack([s[1] for s in segs[2:]])
    assert np.allclose((ends - 0.0) @ prong, 0.0, atol=1e-12)  # all prong ends in the tip's plane
