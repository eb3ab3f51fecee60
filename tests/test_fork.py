"""Fork geometry: tilt, azimuth and prong line of known orientations; the authors' angle; the level axis."""

import math

import numpy as np
import pytest

from curvvae import fork
from curvvae.data.geometry import quat_from_axis_angle, quat_multiply, rotate

# Tines straight down with the prong line (fork x) along world y: the fork frame turned by bend - 180 deg
# about its x (tines from (0, sin b, cos b) to (0, 0, -1)), then 90 deg about the vertical.
DOWN = quat_multiply(quat_from_axis_angle([0, 0, 1], math.pi / 2),
                     quat_from_axis_angle([1, 0, 0], fork.PRONG_BEND_RAD - math.pi))


def _tilted(pitch_deg, yaw_deg=0.0, roll_about_prongs_deg=0.0):
    """Tines down, turned about the tines, tipped forward about world y, then yawed about world z."""
    q = quat_multiply(DOWN, quat_from_axis_angle(fork.PRONGS_FORK, math.radians(roll_about_prongs_deg)))
    q = quat_multiply(quat_from_axis_angle([0, 1, 0], -math.radians(pitch_deg)), q)
    return quat_multiply(quat_from_axis_angle([0, 0, 1], math.radians(yaw_deg)), q)


def test_the_tines_are_bent_off_the_centre_line_toward_fork_y():
    assert np.allclose(fork.PRONGS_FORK, [0.0, math.sin(0.4), math.cos(0.4)])
    q = DOWN[None]
    assert np.allclose(fork.prongs(q)[0], [0, 0, -1], atol=1e-12)
    # the centre line (handle end -> tip) leans back by the bend when the tines point straight down
    assert fork.off_down_deg(fork.centre_line(q))[0] == pytest.approx(math.degrees(0.4), abs=1e-9)


@pytest.mark.parametrize("pitch, yaw", [(0.0, 0.0), (30.0, 0.0), (45.0, 20.0), (60.0, -120.0), (170.0, 90.0)])
def test_tilt_and_azimuth_of_a_tipped_fork(pitch, yaw):
    q = _tilted(pitch, yaw)[None]
    assert fork.tilt_deg(q)[0] == pytest.approx(pitch, abs=1e-9)
    if pitch > 0:  # tipping about -y leans the tines toward +x, then the yaw turns that heading
        assert fork.wrap_deg(fork.azimuth_deg(q)[0] - yaw) == pytest.approx(0.0, abs=1e-9)


def test_the_prong_line_stays_level_as_the_fork_tips_and_a_roll_about_the_tines_tips_it():
    for pitch in (10.0, 45.0, 70.0):
        assert fork.prong_line_deg(_tilted(pitch, 30.0)[None])[0] == pytest.approx(0.0, abs=1e-9)
        # turned 20 deg about the tines first, the line drops by asin(sin 20 sin pitch)
        tipped = fork.prong_line_deg(_tilted(pitch, roll_about_prongs_deg=20.0)[None])[0]
        want = math.degrees(math.asin(math.sin(math.radians(20.0)) * math.sin(math.radians(pitch))))
        assert abs(tipped) == pytest.approx(want, abs=1e-9)
    # the other axis across the tines lies in the tilt plane: it drops by the tilt itself
    across = np.cross(fork.PRONGS_FORK, fork.PRONG_LINE_FORK)
    assert abs(fork.prong_line_deg(_tilted(40.0)[None], across)[0]) == pytest.approx(40.0, abs=1e-9)


def test_the_authors_start_angle_is_the_tilt_whenever_the_prong_line_is_level():
    rng = np.random.default_rng(5)
    level = np.stack([_tilted(p, y) for p, y in zip(rng.uniform(1, 89, 50), rng.uniform(-180, 180, 50))])
    assert np.allclose(fork.authors_start_angle_deg(level), fork.tilt_deg(level), atol=1e-9)
    # their e_x is one of three Euler angles: a rolled fork reads differently
    rolled = np.stack([_tilted(45.0, 0.0, 25.0)])
    assert abs(fork.authors_start_angle_deg(rolled)[0] - fork.tilt_deg(rolled)[0]) > 1.0


def test_level_axis_recovers_the_axis_a_set_of_orientations_keeps_level():
    rng = np.random.default_rng(3)
    spin = 35.0  # the demonstrators hold the fork turned 35 deg about its tines from the prong line
    quats = np.stack([_tilted(p, y, spin) for p, y in zip(rng.uniform(15, 65, 40), rng.uniform(-40, 40, 40))])
    u = fork.level_axis(quats)
    want = rotate(quat_from_axis_angle(fork.PRONGS_FORK, -math.radians(spin)), fork.PRONG_LINE_FORK)
    assert abs(abs(u @ want) - 1.0) < 1e-9 and u @ fork.PRONG_LINE_FORK >= 0
    assert abs(u @ fork.PRONGS_FORK) < 1e-12
    assert np.abs(fork.prong_line_deg(quats, u)).max() < 1e-6


def test_a_prong_axis_must_be_a_fork_frame_direction_across_the_tines():
    assert np.allclose(fork.check_axis([2.0, 0.0, 0.0]), [1.0, 0.0, 0.0])
    across = [0.0, math.cos(0.4), -math.sin(0.4)]
    assert np.allclose(fork.check_axis(across), across)
    for bad in ([0, 0, 1], [0, 1, 0], [0, 0, 0], [1, 0, 0.5], [1, np.nan, 0], [1, 0]):
        with pytest.raises(ValueError, match="prong axis"):
            fork.check_axis(bad)


def test_glyph_tines_end_at_the_tip_plane_and_the_handle_runs_toward_the_handle_end():
    q = _tilted(30.0)
    segs = fork.fork_glyph(q, np.zeros(3), n_prongs=4)
    assert len(segs) == 2 + 4
    handle = segs[0][1] - segs[0][0]
    prong = fork.prongs(q[None])[0]
    assert handle @ prong < 0 and math.isclose(np.linalg.norm(handle), 0.12)
    end = -fork.TIP_OFFSET_M * fork.centre_line(q[None])[0]  # the handle's end, the tip at the origin
    assert np.allclose(np.cross(handle, end - segs[0][0]), 0.0, atol=1e-12)
    ends = np.stack([s[1] for s in segs[2:]])
    assert np.allclose(ends @ prong, 0.0, atol=1e-12)  # all tine ends in the tip's plane
