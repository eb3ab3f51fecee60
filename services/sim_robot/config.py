"""Settings of the sim robot (layered: defaults -> TOML [sim_robot] -> CURVVAE_* env -> flags).

The scene is in the robot base frame (x forward, z up, metres). The arm stands on
the table (top at z = 0); the home pose puts the fork tip about 0.5 m in front of
the base at 0.25 m height, right above the plate with the banana slice at x = 0.5.
`FoodSettings` are the slice's physics and the fork's skewering model (`food.py`;
docs/reproduction.md, section 7, has the sources of the defaults).

This module only declares settings: no pybullet, no zenoh.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Literal

from curvvae.robot.gen3 import GEN3_LIMITS, HOME_Q_RAD, JOINT_NAMES
from curvvae_proto.messages import FOOD_JITTER_MAX_M, SNAPSHOT_DEFAULT_PX, SNAPSHOT_MAX_PX, SNAPSHOT_MIN_PX
from services.runtime.config import RT_PRIORITY_MAX, ServiceSettings, setting
from services.runtime.robot import RobotSettings


def _n(n: int):
    def check(values: tuple[float, ...]) -> str | None:
        if len(values) != n:
            return f"expected {n} numbers, got {len(values)}"
        if not all(math.isfinite(v) for v in values):
            return "expected finite numbers"
        return None
    return check


def _positive(n: int):
    count = _n(n)

    def check(values: tuple[float, ...]) -> str | None:
        return count(values) or (None if all(v > 0 for v in values) else "expected positive numbers")
    return check


def _joint_angles(q: tuple[float, ...]) -> str | None:
    reason = _n(len(JOINT_NAMES))(q)
    if reason:
        return reason
    for name, v, lo, hi in zip(JOINT_NAMES, q, GEN3_LIMITS.position_lo_rad, GEN3_LIMITS.position_hi_rad):
        if not lo <= v <= hi:
            return f"{name} = {v} rad is outside its limits [{lo}, {hi}]"
    return None


@dataclasses.dataclass(frozen=True)
class SceneSettings:
    """What stands in front of the arm: a static table and plate (they stop the arm and show up as contacts)
    and the banana slice's size and marked location (a dynamic body the arm never collides with, `food.py`)."""

    table_xyz_m: tuple[float, ...] = setting((0.3, 0.0, 0.0), help="centre of the table's top surface (m); the "
                                             "arm's base stands on it (a fixed base never collides with static bodies)",
                                             check=_n(3))
    table_size_m: tuple[float, ...] = setting((1.2, 1.0, 0.04), help="table length (x), width (y), thickness (m)",
                                              check=_positive(3))
    plate_xyz_m: tuple[float, ...] = setting((0.5, 0.0, 0.0), help="centre of the plate's underside (m)", check=_n(3))
    plate_radius_m: float = setting(0.11, help="plate radius (m)", min=0.005, max=1.0)
    plate_height_m: float = setting(0.015, help="plate thickness (m)", min=0.001, max=0.2)
    banana_xyz_m: tuple[float, ...] = setting((0.5, 0.0, 0.015), help="the marked location: centre of the banana "
                                              "slice's underside where it is placed, on the plate's top (m)",
                                              check=_n(3))
    banana_radius_m: float = setting(0.015, help="banana slice radius (m): a 3 cm disc", min=0.002, max=0.2)
    banana_height_m: float = setting(0.015, help="banana slice thickness (m): the paper's ~1.5 cm slices",
                                     min=0.001, max=0.2)


@dataclasses.dataclass(frozen=True)
class FoodSettings:
    """The banana slice's physics and the fork's skewering model (`food.py`). Forces are per tine (4 tines)."""

    density_kg_m3: float = setting(950.0, help="banana flesh density (kg/m³); the slice's mass is this times its "
                                   "volume (10 g for the default 3 cm x 1.5 cm disc)", min=100.0, max=3000.0)
    # the presets are the contract's (curvvae_proto.messages.PLATE_PRESETS), each with a friction_<preset> below
    plate: Literal["paper", "ceramic"] = setting("paper", help="plate preset: its friction_* is the slice-on-plate "
                                                 "friction coefficient (a place request may choose another)")
    friction_paper: float = setting(0.5, help="friction coefficient of the slice on the paper plate (static = "
                                    "kinetic, Coulomb)", min=0.01, max=2.0)
    friction_ceramic: float = setting(0.25, help="friction coefficient of the slice on the glazed ceramic plate",
                                      min=0.01, max=2.0)
    puncture_force_n: float = setting(0.75, help="force along a tine at which it punctures the slice's skin "
                                      "(N per tine in contact)", min=0.01, max=100.0)
    tine_stiffness_n_m: float = setting(400.0, help="before the puncture: the flesh's resistance to a tine tip "
                                        "pressing into it (N/m per tine)", min=1.0, max=5000.0)
    tine_damping_n_s_m: float = setting(1.0, help="before the puncture: damping of that contact (N·s/m per tine)",
                                        min=0.0, max=10.0)
    tine_friction: float = setting(0.4, help="before the puncture: friction coefficient of a tine tip on the "
                                   "slice's surface (the tangential force it can pass on, over the normal one)",
                                   min=0.0, max=2.0)
    hold_n_per_m: float = setting(4.0, help="after the puncture: friction along the tines per metre of inserted "
                                  "tine (N/m); the hold is this times the inserted length of all tines",
                                  min=0.0, max=1000.0)
    cut_n_per_m: float = setting(100.0, help="after the puncture: force across the tines per metre of inserted "
                                 "tine at which they cut through the flesh sideways (N/m)", min=0.0, max=100000.0)
    jitter_m: float = setting(0.005, help="a place request without jitter_m puts the slice this far from the "
                              "marked location at most (uniform over the disc, m); the slice placed at start-up "
                              "sits on the mark", min=0.0, max=FOOD_JITTER_MAX_M)
    push_report_m: float = setting(0.002, help="a push that moves the slice farther than this across the plate "
                                   "without puncturing it is reported (event food_pushed)", min=0.0, max=1.0)

    def friction(self, plate: str) -> float:
        """The friction coefficient of a preset."""
        return getattr(self, f"friction_{plate}")


@dataclasses.dataclass(frozen=True)
class CameraSettings:
    """The snapshot camera: an orbit around a target point, rendered headless (pybullet's tiny renderer)."""

    # the wire's default size and bounds: a query without payload and one with an empty one get the same image
    width_px: int = setting(SNAPSHOT_DEFAULT_PX[0], help="snapshot width when a query asks for no size",
                            min=SNAPSHOT_MIN_PX, max=SNAPSHOT_MAX_PX[0])
    height_px: int = setting(SNAPSHOT_DEFAULT_PX[1], help="snapshot height when a query asks for no size",
                             min=SNAPSHOT_MIN_PX, max=SNAPSHOT_MAX_PX[1])
    target_m: tuple[float, ...] = setting((0.3, 0.0, 0.2), help="point the camera looks at (m)", check=_n(3))
    distance_m: float = setting(1.5, help="camera distance from the target (m)", min=0.1, max=20.0)
    yaw_deg: float = setting(50.0, help="camera yaw about the vertical (deg)", min=-360.0, max=360.0)
    pitch_deg: float = setting(-25.0, help="camera pitch (deg, negative looks down)", min=-89.0, max=89.0)
    fov_deg: float = setting(55.0, help="vertical field of view (deg)", min=5.0, max=150.0)


@dataclasses.dataclass(frozen=True)
class SimRobotSettings(ServiceSettings):
    """curvvae-sim-robot: a pybullet Kinova Gen3 that takes joint efforts and publishes joint state."""

    name: str = setting("sim_robot", help="service name: liveliness key, event key and metric prefix")
    mode: Literal["free", "lockstep"] = setting(
        "free", help="free: real time at physics_hz, applying the latest effort like the hardware; "
        "lockstep: each effort message advances physics_hz/state_hz steps, then one state is published "
        "(deterministic, as fast as the messages come)")
    physics_hz: int = setting(1000, help="physics steps per simulated second (fixed time step)", min=100, max=10000)
    state_hz: int = setting(500, help="RobotState messages per simulated second; must divide physics_hz",
                            min=1, max=10000)
    effort_timeout_s: float = setting(
        0.05, help="free mode: with no effort for this long the brake holds the joints where they are "
        "(like the Gen3's safety stop) until efforts arrive again", min=0.001, max=60.0)
    republish_s: float = setting(
        0.05, help="lockstep: while no effort comes, re-send the latest state (same seq, same stamp) this often",
        min=0.005, max=10.0)
    io_rt_priority: int = setting(0, help="SCHED_FIFO priority for Zenoh's threads (they inherit it from the "
                                  "thread that opens the session; 1..99, below rt_priority; 0 = normal "
                                  "scheduling): keeps state and efforts flowing when other work loads the CPUs",
                                  min=0, max=RT_PRIORITY_MAX)
    rt_priority: int = setting(0, help="free mode: SCHED_FIFO priority of the physics loop (1..99; 0 = normal "
                               "scheduling); refused without CAP_SYS_NICE / an rtprio limit, with a warning",
                               min=0, max=RT_PRIORITY_MAX)
    cpu_affinity: tuple[int, ...] = setting((), help="CPUs the physics loop may run on (empty = any)")
    keep_cpu_awake: bool = setting(False, help="spin an idle-priority (SCHED_IDLE) process on each CPU of cpu_affinity, so those CPUs never halt between periods: on a virtual machine a halted vCPU wakes late and runs cold (the user-space stand-in for the kernel's idle=poll). Uses the rest of those CPUs at idle priority; needs cpu_affinity")
    spin_us: int = setting(150, help="free mode: busy-wait this long before each step's deadline instead of "
                           "sleeping (sleep wake-up jitter is ~50-100 µs)", min=0, max=5000)
    initial_q_rad: tuple[float, ...] = setting(HOME_Q_RAD, help="joint angles at start (rad, joint_1..joint_7)",
                                               check=_joint_angles)
    joint_damping_nm_s_rad: float = setting(
        0.05, help="viscous damping in every joint (N·m·s/rad), a stand-in for the gearboxes' losses; "
        "applied explicitly by pybullet, so values above ~0.5 make the light wrist joints unstable at 1 kHz",
        min=0.0, max=0.5)
    brake_torque_scale: float = setting(
        4.0, help="the brake holds with up to this many times each joint's effort limit (brakes outhold motors)",
        min=1.0, max=100.0)
    record_path: Path | None = setting(None, help="write the run (t, q, dq, tau, tip pose at state rate) to this "
                                       ".npz file at shutdown")
    record_max_s: float = setting(600.0, help="stop recording after this much simulated time (bounds memory: "
                                  "~230 B per state)", min=0.0, max=86400.0)
    scene: SceneSettings = setting(default_factory=SceneSettings, help="table, plate and banana slice")
    food: FoodSettings = setting(default_factory=FoodSettings, help="the slice's physics, the plate's friction and "
                                 "the skewering model")
    camera: CameraSettings = setting(default_factory=CameraSettings, help="snapshot camera")
    robot: RobotSettings = setting(default_factory=RobotSettings, help="the arm's description (fork mount)")

    def __post_init__(self) -> None:
        if self.physics_hz % self.state_hz:
            raise ValueError(f"state_hz {self.state_hz} must divide physics_hz {self.physics_hz} "
                             "(a whole number of physics steps per state)")

    @property
    def steps_per_state(self) -> int:
        return self.physics_hz // self.state_hz
