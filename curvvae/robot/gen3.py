"""The Kinova Gen3 7-DOF with a Robotiq 2F-85 and a fork: limits and a URDF, written from the table.

Every number comes from docs/gen3.md (Kinova's Gen3 "V12" robot
description and user guide). Collision shapes are primitives (no meshes). The
fork tip is a fixed frame `fork_tip` whose offset and rotation in the gripper
come from `ForkMount` (the paper's "calibrated location and orientation in the
gripper"), never from constants in the code that uses it.

Frames: `base_link` is the robot base; `end_effector_link` is the tool flange;
`gripper_link` is the 2F-85's body; `grasp_link` is the point between the
fingers; `fork_tip` is the demonstration data's fork frame (`curvvae.data.raw`):
+z along the fork's centre line toward the tip, the tines bent PRONG_BEND_RAD
off it toward +y and spread along +x.

This module only builds data and text: no pybullet, no Pinocchio.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from curvvae.data.raw import PRONG_BEND_RAD, PRONGS_FORK
from curvvae_proto.messages import N_JOINTS

JOINT_NAMES = tuple(f"joint_{i}" for i in range(1, N_JOINTS + 1))
TIP_FRAME = "fork_tip"
BASE_FRAME = "base_link"


class LimitError(ValueError):
    """A limit table that is malformed; the message names the joint, the quantity and the value."""


@dataclasses.dataclass(frozen=True)
class JointLimits:
    """Per-joint limits, index i = joint_{i+1}. Continuous joints have position limits of ±inf."""

    position_lo_rad: tuple[float, ...]
    position_hi_rad: tuple[float, ...]
    velocity_rad_s: tuple[float, ...]
    acceleration_rad_s2: tuple[float, ...]
    effort_nm: tuple[float, ...]
    names: tuple[str, ...] = JOINT_NAMES

    def __post_init__(self) -> None:
        for field in ("position_lo_rad", "position_hi_rad", "velocity_rad_s", "acceleration_rad_s2", "effort_nm"):
            values = getattr(self, field)
            if len(values) != len(self.names):
                raise LimitError(f"{field}: expected {len(self.names)} values (one per joint), got {len(values)}")
            for name, v in zip(self.names, values):
                if not isinstance(v, (int, float)) or math.isnan(v):
                    raise LimitError(f"{field} of {name}: expected a number, got {v!r}")
                if field not in ("position_lo_rad", "position_hi_rad") and not (0.0 < v < math.inf):
                    raise LimitError(f"{field} of {name}: must be positive and finite, got {v}")
        for name, lo, hi in zip(self.names, self.position_lo_rad, self.position_hi_rad):
            if not lo < hi:
                raise LimitError(f"position limits of {name}: lower {lo} must be below upper {hi}")

    @property
    def continuous(self) -> tuple[bool, ...]:
        return tuple(math.isinf(lo) and math.isinf(hi) for lo, hi in zip(self.position_lo_rad, self.position_hi_rad))

    def arrays(self) -> dict[str, np.ndarray]:
        """The limits as float64 arrays of shape (7,), for vectorised checks."""
        return {f: np.asarray(getattr(self, f), dtype=np.float64) for f in
                ("position_lo_rad", "position_hi_rad", "velocity_rad_s", "acceleration_rad_s2", "effort_nm")}


_INF = math.inf
_DEG = math.pi / 180.0

# Position limits from the URDF (the user guide's degrees agree to 0.01 rad); velocity: the URDF's
# conservative 0.8727 rad/s (50°/s) for trajectory following; acceleration: the user guide.
GEN3_LIMITS = JointLimits(
    position_lo_rad=(-_INF, -2.41, -_INF, -2.66, -_INF, -2.23, -_INF),
    position_hi_rad=(_INF, 2.41, _INF, 2.66, _INF, 2.23, _INF),
    velocity_rad_s=(0.8727,) * 7,
    acceleration_rad_s2=(297.94 * _DEG,) * 4 + (572.95 * _DEG,) * 3,
    effort_nm=(39.0,) * 4 + (9.0,) * 3,
)

# Where the arm starts and rests: the fork tip ~0.5 m in front of the base, ~0.25 m up, the fork's centre line
# straight down (the demonstrations start within ~20 deg of that). Each service's settings can override it.
HOME_Q_RAD = tuple(math.radians(d) for d in (0.0, 27.0, 180.0, -52.5, 0.0, -100.5, 90.0))

# (parent, child, xyz, rpy) for the seven actuated joints, from the table.
_PI = math.pi
_JOINTS = (
    ("base_link", "shoulder_link", (0, 0, 0.15643), (_PI, 0, 0)),
    ("shoulder_link", "half_arm_1_link", (0, 0.005375, -0.12838), (_PI / 2, 0, 0)),
    ("half_arm_1_link", "half_arm_2_link", (0, -0.21038, -0.006375), (-_PI / 2, 0, 0)),
    ("half_arm_2_link", "forearm_link", (0, 0.006375, -0.21038), (_PI / 2, 0, 0)),
    ("forearm_link", "spherical_wrist_1_link", (0, -0.20843, -0.006375), (-_PI / 2, 0, 0)),
    ("spherical_wrist_1_link", "spherical_wrist_2_link", (0, 0.00017505, -0.10593), (_PI / 2, 0, 0)),
    ("spherical_wrist_2_link", "bracelet_link", (0, -0.10593, -0.00017505), (-_PI / 2, 0, 0)),
)

# link -> (com xyz, mass, (ixx, ixy, ixz, iyy, iyz, izz)), from the table.
_INERTIALS = {
    "base_link": ((-0.000648, -0.000166, 0.084487), 1.697, (0.004622, 9e-6, 6e-5, 0.004495, 9e-6, 0.002079)),
    "shoulder_link": ((-2.3e-5, -0.010364, -0.07336), 1.3773, (0.00457, 1e-6, 2e-6, 0.004831, 0.000448, 0.001409)),
    "half_arm_1_link": ((-4.4e-5, -0.09958, -0.013278), 1.1636, (0.011088, 5e-6, 0, 0.001072, -0.000691, 0.011255)),
    "half_arm_2_link": ((-4.4e-5, -0.006641, -0.117892), 1.1636, (0.010932, 0, -7e-6, 0.011127, 0.000606, 0.001043)),
    "forearm_link": ((-1.8e-5, -0.075478, -0.015006), 0.9302, (0.008147, -1e-6, 0, 0.000631, -0.0005, 0.008316)),
    "spherical_wrist_1_link": ((1e-6, -0.009432, -0.063883), 0.6781, (0.001596, 0, 0, 0.001607, 0.000256, 0.000399)),
    "spherical_wrist_2_link": ((1e-6, -0.045483, -0.00965), 0.6781, (0.001641, 0, 0, 0.00041, -0.000278, 0.001641)),
    "bracelet_link": ((-0.000281, -0.011402, -0.029798), 0.5006, (0.000587, 3e-6, 3e-6, 0.000369, 0.000118, 0.000609)),
}

# Collision primitives per arm link: a capsule-like cylinder along the segment to the next joint.
# (radius, length, xyz of the cylinder centre, rpy) in the link frame; sized from the joint offsets.
_COLLISION = {
    "base_link": (0.055, 0.15, (0, 0, 0.075), (0, 0, 0)),
    "shoulder_link": (0.05, 0.128, (0, 0, -0.064), (0, 0, 0)),
    "half_arm_1_link": (0.045, 0.21, (0, -0.105, 0), (_PI / 2, 0, 0)),
    "half_arm_2_link": (0.045, 0.21, (0, 0, -0.105), (0, 0, 0)),
    "forearm_link": (0.04, 0.208, (0, -0.104, 0), (_PI / 2, 0, 0)),
    "spherical_wrist_1_link": (0.035, 0.106, (0, 0, -0.053), (0, 0, 0)),
    "spherical_wrist_2_link": (0.035, 0.106, (0, -0.053, 0), (_PI / 2, 0, 0)),
    "bracelet_link": (0.035, 0.06, (0, 0, -0.03), (0, 0, 0)),
}

GRIPPER_MASS_KG = 0.925
GRIPPER_GRASP_Z_M = 0.14  # the 2F-85's grasp point beyond end_effector_link (0.12-0.16 m, docs/gen3.md)
FORK_MASS_KG = 0.05
FORK_TINES_M = 0.04  # length of the bent head (tines) of the fork, back from the tip


@dataclasses.dataclass(frozen=True)
class ForkMount:
    """Where the fork tip sits in the gripper: offset (m) and rotation (rpy, rad) from `grasp_link`.

    The default holds the fork's centre line straight out of the fingers, along the
    gripper's +z, the tip 0.16 m beyond the grasp point (0.30 m beyond the tool flange).
    """

    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.16)
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for field, limit in (("xyz_m", 0.5), ("rpy_rad", 2 * math.pi)):
            values = getattr(self, field)
            if len(values) != 3 or not all(isinstance(v, (int, float)) and abs(v) <= limit for v in values):
                raise LimitError(f"ForkMount.{field}: expected 3 finite numbers within ±{limit}, got {values!r}")


def _f(v: float) -> str:
    return repr(float(v))


def _v(xs) -> str:
    return " ".join(_f(x) for x in xs)


def _inertial(com, mass, inertia) -> str:
    ixx, ixy, ixz, iyy, iyz, izz = inertia
    return (f'    <inertial><origin xyz="{_v(com)}" rpy="0 0 0"/><mass value="{_f(mass)}"/>'
            f'<inertia ixx="{_f(ixx)}" ixy="{_f(ixy)}" ixz="{_f(ixz)}" iyy="{_f(iyy)}" iyz="{_f(iyz)}" '
            f'izz="{_f(izz)}"/></inertial>\n')


def _cylinder(radius, length, xyz, rpy, visual=True) -> str:
    geo = f'<geometry><cylinder radius="{_f(radius)}" length="{_f(length)}"/></geometry>'
    org = f'<origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/>'
    out = f"    <collision>{org}{geo}</collision>\n"
    if visual:
        out += f'    <visual>{org}{geo}<material name="grey"/></visual>\n'
    return out


def _box(size, xyz, rpy=(0, 0, 0)) -> str:
    geo = f'<geometry><box size="{_v(size)}"/></geometry>'
    org = f'<origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/>'
    return f'    <collision>{org}{geo}</collision>\n    <visual>{org}{geo}<material name="dark"/></visual>\n'


def _empty_link(name: str) -> str:
    # pybullet gives a link without <inertial> a mass of 1 kg; a tiny explicit one keeps both models equal
    return f'  <link name="{name}">\n{_inertial((0, 0, 0), 1e-4, (1e-9, 0, 0, 1e-9, 0, 1e-9))}  </link>\n'


def _fixed(name, parent, child, xyz, rpy) -> str:
    return (f'  <joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/></joint>\n')


def _rotation(rpy) -> np.ndarray:
    """URDF rpy (fixed axes x, y, z) -> rotation matrix Rz(y) Ry(p) Rx(r)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _rpy_along(d) -> tuple[float, float, float]:
    """URDF rpy of a frame whose +z points along d (Ry(p) Rx(r) e_z = d, no yaw)."""
    d = np.asarray(d, dtype=np.float64) / np.linalg.norm(d)
    return (-math.asin(float(np.clip(d[1], -1.0, 1.0))), math.atan2(float(d[0]), float(d[2])), 0.0)


def _box_inertia(mass, sx, sy, sz):
    return (mass * (sy**2 + sz**2) / 12, 0.0, 0.0, mass * (sx**2 + sz**2) / 12, 0.0, mass * (sx**2 + sy**2) / 12)


def urdf(mount: ForkMount = ForkMount(), limits: JointLimits = GEN3_LIMITS) -> str:
    """The URDF text of the arm, the gripper, the fork and the `fork_tip` frame."""
    out = ['<?xml version="1.0"?>\n<robot name="gen3_2f85_fork">\n',
           '  <material name="grey"><color rgba="0.75 0.75 0.78 1"/></material>\n',
           '  <material name="dark"><color rgba="0.2 0.2 0.2 1"/></material>\n']
    links = ["base_link"] + [child for _, child, _, _ in _JOINTS]
    for link in links:
        com, mass, inertia = _INERTIALS[link]
        out.append(f'  <link name="{link}">\n{_inertial(com, mass, inertia)}{_cylinder(*_COLLISION[link])}  </link>\n')
    for i, (parent, child, xyz, rpy) in enumerate(_JOINTS):
        name = limits.names[i]
        cont = limits.continuous[i]
        kind = "continuous" if cont else "revolute"
        lim = (f'<limit effort="{_f(limits.effort_nm[i])}" velocity="{_f(limits.velocity_rad_s[i])}"'
               + ("" if cont else f' lower="{_f(limits.position_lo_rad[i])}" upper="{_f(limits.position_hi_rad[i])}"')
               + "/>")
        out.append(f'  <joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
                   f'<origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/><axis xyz="0 0 1"/>{lim}</joint>\n')

    # tool flange, gripper body, grasp point, fork, fork tip
    out.append(_empty_link("end_effector_link"))
    out.append(_fixed("end_effector", "bracelet_link", "end_effector_link", (0, 0, -0.061525), (_PI, 0, 0)))
    gx, gy, gz = 0.08, 0.06, 0.12
    out.append(f'  <link name="gripper_link">\n'
               f'{_inertial((0, 0, 0.06), GRIPPER_MASS_KG, _box_inertia(GRIPPER_MASS_KG, gx, gy, gz))}'
               f'{_box((gx, gy, gz), (0, 0, 0.06))}  </link>\n')
    out.append(_fixed("gripper_mount", "end_effector_link", "gripper_link", (0, 0, 0), (0, 0, 0)))
    out.append(_empty_link("grasp_link"))
    out.append(_fixed("grasp_point", "gripper_link", "grasp_link", (0, 0, GRIPPER_GRASP_Z_M), (0, 0, 0)))
    # the fork, in the tip's frame: the tines (a thin box along PRONGS_FORK back from the tip) and the handle
    # (a box from where the tines start to the grasp point)
    base = -FORK_TINES_M * PRONGS_FORK
    grasp = -_rotation(mount.rpy_rad).T @ np.asarray(mount.xyz_m, dtype=np.float64)
    handle = grasp - base
    length = max(float(np.linalg.norm(handle)), 1e-3)
    out.append(f'  <link name="fork_link">\n'
               f'{_inertial((base + grasp) / 2, FORK_MASS_KG, _box_inertia(FORK_MASS_KG, 0.02, 0.004, length))}'
               f'{_box((0.02, 0.004, FORK_TINES_M), base / 2, (-PRONG_BEND_RAD, 0, 0))}'
               f'{_box((0.012, 0.004, length), (base + grasp) / 2, _rpy_along(handle))}  </link>\n')
    out.append(_empty_link("fork_tip"))
    out.append(_fixed("fork_mount", "grasp_link", "fork_tip", mount.xyz_m, mount.rpy_rad))
    out.append(_fixed("fork_body", "fork_tip", "fork_link", (0, 0, 0), (0, 0, 0)))
    out.append("</robot>\n")
    return "".join(out)


def write_urdf(mount: ForkMount = ForkMount(), limits: JointLimits = GEN3_LIMITS,
               directory: str | os.PathLike | None = None) -> Path:
    """Write the URDF to a file (pybullet loads files only) and return its path."""
    text = urdf(mount, limits)
    directory = Path(directory) if directory is not None else Path(tempfile.gettempdir())
    directory.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix="gen3_", suffix=".urdf", dir=directory)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return Path(name)
