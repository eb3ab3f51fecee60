"""The controller's settings: defaults are valid, bad values name the setting and the joint."""

from __future__ import annotations

import pytest

from services.runtime.config import ConfigError, load_settings
from services.rt_controller.config import RtControllerSettings
from services.rt_controller.core import ControllerConfig
from services.rt_controller.main import controller_config
from tests.services.defaults import differences


def test_defaults_describe_the_500_hz_realtime_controller():
    s = load_settings(RtControllerSettings, [], env={})
    assert s.name == "rt_controller" and s.clock == "realtime" and s.period_s == pytest.approx(0.002)
    assert s.rt_priority == 0 and not s.mlockall and s.cpu_affinity == ()  # realtime options are opt-in
    c = controller_config(s)
    assert c.stale_timeout_s == 0.010 and c.gains.kp[0] == pytest.approx(1875.0)


def test_lockstep_uses_the_longer_wall_clock_timeout():
    s = load_settings(RtControllerSettings, ["--clock", "lockstep", "--lockstep-stale-timeout-s", "2"], env={})
    assert controller_config(s).stale_timeout_s == 2.0


def test_gains_come_one_per_joint_from_flags_or_environment():
    s = load_settings(RtControllerSettings, ["--kp-per-s2", "1,2,3,4,5,6,7"],
                      env={"CURVVAE_KD_PER_S": "10,10,10,10,10,10,10"})
    assert s.kp_per_s2 == (1, 2, 3, 4, 5, 6, 7) and s.kd_per_s == (10.0,) * 7


@pytest.mark.parametrize("argv,words", [
    (["--kp-per-s2", "1,2,3"], "kp_per_s2 = '1,2,3' (from flag --kp-per-s2): expected 7 numbers"),
    (["--ki-per-s3", "1,1,1,1,1,1,-1"], "joint_7: expected a finite number >= 0"),
    (["--clock", "wallclock"], "must be one of realtime, lockstep"),
    (["--rt-priority", "120"], "rt_priority"),
    (["--spin-tail-us", "3000"], "longer than the period"),
])
def test_bad_settings_are_refused_naming_the_setting(argv, words):
    with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace(")", r"\)")):
        load_settings(RtControllerSettings, argv, env={})


def test_the_deployed_configuration_is_the_cores_default():
    """The settings take ControllerConfig's defaults from its declaration, as every service's take its core's."""
    service = controller_config(load_settings(RtControllerSettings, [], env={}))
    assert differences(ControllerConfig(gains=service.gains), service) == []
    assert service.state_velocity_fault_rad_s == pytest.approx(2 * 0.8727)


def test_a_setting_that_drifts_from_the_core_is_found():
    s = load_settings(RtControllerSettings, ["--rate-hz", "1000", "--path-tolerance-rad", "0.1"], env={})
    service = controller_config(s)
    assert [d.split(":")[0] for d in differences(ControllerConfig(gains=service.gains), service)] == [
        "period_s", "path_tolerance_rad"]
