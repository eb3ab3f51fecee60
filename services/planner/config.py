"""Settings of the planner (layered: defaults -> TOML [planner] -> CURVVAE_* env -> flags)."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from curvvae_proto.messages import DEFAULT_MODEL, DURATION_S_DEFAULT, N_WAYPOINTS, WAYPOINTS_RANGE
from services.runtime.config import ServiceSettings, setting
from services.runtime.robot import RobotSettings

from .core import PlannerConfig

# The planner core's configuration is the one source of every default below that it reads: each such
# setting takes its default from it (in the setting's units), and `planner_config` gives back exactly
# `PlannerConfig()` when nothing is set (tests/services/planner/test_config.py). What the planner asks of
# the model server defaults to the wire's own defaults (curvvae_proto.messages).
CORE = PlannerConfig()
DURATION_RANGE_S = (0.1, 600.0)  # a learned motion's duration (the console's previews keep to it too)


def _n(k: int):
    return lambda v: None if len(v) == k else f"expected {k} numbers, got {len(v)}"


@dataclasses.dataclass(frozen=True)
class PlannerSettings(ServiceSettings):
    """curvvae-planner: fork/latent -> model server -> checked, timed joint trajectory -> rt controller."""

    name: str = setting("planner", help="service name: liveliness key, event key and metric prefix")
    robot: RobotSettings = setting(default_factory=RobotSettings, help="the arm's description (fork mounting)")
    model: str = setting(DEFAULT_MODEL, help="model used when a command names none")
    n_waypoints: int = setting(N_WAYPOINTS, help="fork-tip waypoints asked of the model server",
                               min=WAYPOINTS_RANGE[0], max=WAYPOINTS_RANGE[1])
    duration_s: float = setting(DURATION_S_DEFAULT, help="duration of the learned motion when a command gives "
                                "none (it lasts that long where the joint limits allow, else as short as they "
                                "allow; a command may ask for the fastest outright)",
                                min=DURATION_RANGE_S[0], max=DURATION_RANGE_S[1])
    food_xyz_m: tuple[float, ...] = setting(CORE.food_xyz_m, help="where the trajectories' origin (impact "
                                            "point, lowest Z) goes in the robot base frame (m): the plate's top "
                                            "under the food", check=_n(3))
    food_yaw_deg: float = setting(math.degrees(CORE.food_yaw_rad), help="heading of the demonstrations' frame "
                                  "about the base's vertical (deg), tried first; 180 puts the demonstrator across the "
                                  "plate from the arm, where most motions fit the wrist. A motion that does not fit is "
                                  "tried at other headings (the plate is round); the plan report says which one it "
                                  "uses", min=-180.0, max=180.0)
    approach_height_m: float = setting(CORE.approach_height_m, help="come down onto the trajectory's start from this "
                                       "far above it", min=0.0, max=0.5)
    max_position_error_mm: float = setting(CORE.max_position_error_m * 1e3, help="IK residual a waypoint may keep (mm)",
                                           min=0.01, max=50.0)
    max_rotation_error_deg: float = setting(math.degrees(CORE.max_rotation_error_rad),
                                            help="IK rotation residual a waypoint may keep (deg)", min=0.01, max=30.0)
    min_limit_margin_rad: float = setting(CORE.min_limit_margin_rad, help="limited joints stay this far inside their "
                                          "range", min=0.0, max=1.0)
    speed_fraction: float = setting(CORE.timing.speed_fraction, help="fraction of each joint's velocity limit the "
                                    "plan may use", min=0.05, max=1.0)
    jerk_rad_s3: float = setting(CORE.timing.jerk_rad_s3, help="every joint's jerk limit for the timed trajectory "
                                 "(rad/s³); the Gen3's documentation gives none: MoveIt's reference limit for a 7-DoF "
                                 "arm of its size (moveit_resources, panda_moveit_config)", min=1.0, max=100000.0)
    busy_policy: Literal["refuse", "preempt"] = setting("refuse", help="a latent that arrives while a trajectory "
                                                        "executes: refuse it (event) or replace the motion")
    allow_out_of_distribution: bool = setting(False, help="execute latents the model server flags as outside "
                                              "the model's latent distribution (its training latents, or the prior "
                                              "N(0, I) where those are not published)")
    feasibility_workers: int = setting(2, help="worker processes that plan a feasibility map's cells (0: the map's "
                                       "own thread); started with the service, at feasibility_nice", min=0, max=64)
    feasibility_cache: int = setting(32, help="feasibility maps kept for a repeated query (per model, slice, timing "
                                     "and arm pose)", min=0, max=4096)
    feasibility_same_pose_rad: float = setting(1e-4, help="a cached feasibility map is served while every joint is "
                                               "within this of the pose it was planned from (rad)", min=0.0, max=0.01)
    feasibility_nice: int = setting(10, help="how much lower the map's workers run than the planner's execution "
                                    "path (Unix nice increment)", min=0, max=19)
    model_timeout_s: float = setting(2.0, help="how long to wait for the model server (one latent)", min=0.05,
                                     max=60.0)
    feasibility_model_timeout_s: float = setting(30.0, help="how long to wait for the model server's batch of a "
                                                 "feasibility map (n x n latents: 6 MB of waypoints for 41 x 41)",
                                                 min=0.05, max=600.0)
    state_timeout_s: float = setting(0.5, help="robot state older than this is no basis for a plan",
                                     min=0.01, max=60.0)

    def planner_config(self) -> PlannerConfig:
        """The core's configuration with these settings applied; the rest of it is the core's own."""
        return dataclasses.replace(
            CORE, food_xyz_m=tuple(self.food_xyz_m), food_yaw_rad=math.radians(self.food_yaw_deg),
            approach_height_m=self.approach_height_m,
            max_position_error_m=self.max_position_error_mm * 1e-3,
            max_rotation_error_rad=math.radians(self.max_rotation_error_deg),
            min_limit_margin_rad=self.min_limit_margin_rad,
            timing=dataclasses.replace(CORE.timing, speed_fraction=self.speed_fraction,
                                       jerk_rad_s3=self.jerk_rad_s3))
