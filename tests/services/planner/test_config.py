"""The planner's settings: the configuration they deploy is the core's default, and every setting is used."""

from __future__ import annotations

import dataclasses
import math
import typing
from pathlib import Path

import pytest

from services.planner.config import PlannerSettings
from services.planner.core import PlannerConfig
from services.runtime.config import ServiceSettings, load_settings
from services.sim_robot.config import SimRobotSettings
from tests.services.defaults import differences

PLANNER = Path(__file__).resolve().parents[3] / "services" / "planner"


def test_the_deployed_configuration_is_the_cores_default():
    deployed = load_settings(PlannerSettings, [], env={}).planner_config()
    assert differences(PlannerConfig(), deployed) == []


def test_a_setting_that_drifts_from_the_core_is_found():
    # the comparison above can fail: a deployment that puts the food elsewhere, or times faster, differs
    s = load_settings(PlannerSettings, ["--food-xyz-m", "0.5,0,0.02", "--jerk-rad-s3", "250"], env={})
    assert [d.split(":")[0] for d in differences(PlannerConfig(), s.planner_config())] == [
        "food_xyz_m", "timing.jerk_rad_s3"]


def test_the_learned_motions_lowest_point_goes_to_the_sim_plates_top_under_the_slice():
    scene = SimRobotSettings().scene
    x, y, z = PlannerConfig().food_xyz_m
    assert (x, y) == scene.banana_xyz_m[:2] == scene.plate_xyz_m[:2]
    assert z == pytest.approx(scene.plate_xyz_m[2] + scene.plate_height_m) == scene.banana_xyz_m[2]


def _other(value, tp):
    """A different value of the same type."""
    if typing.get_origin(tp) is typing.Literal:
        return next(c for c in typing.get_args(tp) if c != value)
    if isinstance(value, bool):
        return not value
    if isinstance(value, (int, float)):
        return value * 0.5 + 1
    if isinstance(value, tuple):
        return tuple(v + 0.01 for v in value)
    if isinstance(value, str):
        return value + "_other"
    raise TypeError(f"no other value for {value!r}")


OWN = [f for f in dataclasses.fields(PlannerSettings)
       if f.name not in {g.name for g in dataclasses.fields(ServiceSettings)} and f.name != "robot"]


@pytest.mark.parametrize("field", OWN, ids=lambda f: f.name)
def test_every_planner_setting_reaches_the_core_or_the_adapter(field):
    base = PlannerSettings()
    hints = typing.get_type_hints(PlannerSettings)
    changed = dataclasses.replace(base, **{field.name: _other(getattr(base, field.name), hints[field.name])})
    if differences(base.planner_config(), changed.planner_config()):
        return
    read = " ".join((PLANNER / f).read_text() for f in ("adapter.py", "main.py"))
    assert f"settings.{field.name}" in read, f"{field.name} changes neither the core's configuration nor is read"


def test_units_convert_both_ways():
    s = load_settings(PlannerSettings, ["--max-position-error-mm", "2.5", "--max-rotation-error-deg", "3",
                                        "--food-yaw-deg", "-90"], env={})
    c = s.planner_config()
    assert c.max_position_error_m == pytest.approx(2.5e-3)
    assert c.max_rotation_error_rad == pytest.approx(math.radians(3.0))
    assert c.food_yaw_rad == pytest.approx(-math.pi / 2)
