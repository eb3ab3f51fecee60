"""Settings of the realtime controller (layered: defaults -> TOML [rt_controller] -> CURVVAE_* env -> flags).

Gains are per joint (index i = joint_{i+1}) and in acceleration units: each
joint's PID output is a joint acceleration that the arm's joint-space inertia
M(q) turns into efforts (pid.py says why). The defaults put every joint's three
closed-loop poles at −25 rad/s ((s + ω)³: kp = 3ω², kd = 3ω, ki = ω³), tuned
on the simulated arm: on the 64-waypoint ±0.3 rad test trajectory they track
to about 0.5 mrad RMS (goal: 10), and barely change with two ticks of extra
delay (README.md has the figures).

The realtime options (rt_priority, cpu_affinity, mlockall) are off by default
and never required: the systemd unit turns them on; a refusal is a warning.

This module only declares settings: no zenoh, no pinocchio (the core it takes defaults from needs neither).
"""

from __future__ import annotations

import dataclasses
import math
import types
from pathlib import Path
from typing import Literal

from curvvae.robot.gen3 import N_JOINTS
from services.runtime.config import RT_PRIORITY_MAX, ServiceSettings, setting
from services.runtime.robot import RobotSettings

from .core import ControllerConfig

_W = 25.0  # rad/s, the default closed-loop bandwidth of every joint
# The controller core's configuration is the one source of every default below that sets it, as in every
# service: each such setting takes its default from ControllerConfig's declaration (it has none for the
# gains, which are the settings' own), and `main.controller_config` gives back exactly those defaults when
# nothing is set (tests/services/rt_controller/test_config.py).
CORE = types.SimpleNamespace(**{f.name: f.default for f in dataclasses.fields(ControllerConfig)
                                if f.default is not dataclasses.MISSING})


def _per_joint(values: tuple[float, ...]) -> str | None:
    if len(values) != N_JOINTS:
        return f"expected {N_JOINTS} numbers (one per joint), got {len(values)}"
    for i, v in enumerate(values):
        if not (math.isfinite(v) and v >= 0):
            return f"joint_{i + 1}: expected a finite number >= 0, got {v}"
    return None


def _cpus(values: tuple[int, ...]) -> str | None:
    bad = [c for c in values if c < 0]
    return f"CPU numbers must be >= 0, got {bad[0]}" if bad else None


@dataclasses.dataclass(frozen=True)
class RtControllerSettings(ServiceSettings):
    """curvvae-rt-controller: 500 Hz interpolation + PID + gravity feed-forward, with the safety state machine."""

    name: str = setting("rt_controller", help="service name: liveliness key, event key and metric prefix")
    robot: RobotSettings = setting(default_factory=RobotSettings, help="the arm's description (fork mounting)")

    # -- the loop
    clock: Literal["realtime", "lockstep"] = setting(
        "realtime", help="realtime: own timer at rate_hz; lockstep: one tick per new robot state (a lockstep sim), "
        "time = the state's stamp_s")
    rate_hz: float = setting(1.0 / CORE.period_s, help="control rate (Hz)", min=10.0, max=4000.0)
    spin_tail_us: float = setting(500.0, help="sleep until this long before each deadline, then spin (µs)",
                                  min=0.0, max=100000.0)
    stale_timeout_s: float = setting(CORE.stale_timeout_s, help="realtime clock: no new robot state for this long "
                                     "-> FAULT (safe hold)", min=0.001, max=10.0)
    lockstep_stale_timeout_s: float = setting(0.5, help="lockstep clock: no new robot state for this long "
                                              "(wall clock) -> FAULT (safe hold)", min=0.01, max=600.0)
    lockstep_resend_s: float = setting(0.03, help="lockstep: re-send the last effort when the sim re-publishes "
                                       "the state it answered at least this long after it was sent", min=0.001,
                                       max=10.0)
    lockstep_poll_us: float = setting(50.0, help="lockstep: sleep between polls for the next state (µs)",
                                      min=0.0, max=10000.0)

    # -- realtime options (never required)
    io_rt_priority: int = setting(0, help="SCHED_FIFO priority for Zenoh's threads (they inherit it from the "
                                  "thread that opens the session; 1..99, below rt_priority; 0 = normal "
                                  "scheduling): keeps state and efforts flowing when other work loads the CPUs",
                                  min=0, max=RT_PRIORITY_MAX)
    rt_priority: int = setting(0, help="SCHED_FIFO priority of the loop thread (1..99; 0 = normal scheduling)",
                               min=0, max=RT_PRIORITY_MAX)
    cpu_affinity: tuple[int, ...] = setting((), help="CPUs the loop thread may run on (empty = any)", check=_cpus)
    keep_cpu_awake: bool = setting(False, help="spin an idle-priority (SCHED_IDLE) process on each CPU of cpu_affinity, so those CPUs never halt between periods: on a virtual machine a halted vCPU wakes late and runs cold (the user-space stand-in for the kernel's idle=poll). Uses the rest of those CPUs at idle priority; needs cpu_affinity")
    mlockall: bool = setting(False, help="lock the process's memory (mlockall) so the loop never page-faults")
    gil_switch_interval_us: float = setting(100.0, help="CPython GIL switch interval while the loop runs (µs; "
                                            "CPython's default is 5000)", min=10.0, max=100000.0)

    # -- the effort law (acceleration units: the PID output is scaled by the joint-space inertia)
    kp_per_s2: tuple[float, ...] = setting((3 * _W**2,) * N_JOINTS, help="proportional gain per joint (1/s²)",
                                           check=_per_joint)
    ki_per_s3: tuple[float, ...] = setting((_W**3,) * N_JOINTS, help="integral gain per joint (1/s³)",
                                           check=_per_joint)
    kd_per_s: tuple[float, ...] = setting((3 * _W,) * N_JOINTS, help="derivative gain per joint, on the measured "
                                          "velocity (1/s)", check=_per_joint)
    # about 30 % of each joint's effort limit over its inertia at the home pose
    i_limit_rad_s2: tuple[float, ...] = setting((15.0, 10.0, 40.0, 40.0, 40.0, 40.0, 2000.0),
                                                help="integral clamp per joint (rad/s²)", check=_per_joint)
    velocity_feedforward: float = setting(1.0, help="fraction of the reference's slope fed to the D term "
                                          "(0 = pure damping)", min=0.0, max=1.0)
    feedforward_filter_s: float = setting(0.02, help="time constant of the low-pass on the fed-forward slope, "
                                          "which steps at every waypoint (s; 0 = unfiltered)", min=0.0, max=1.0)
    handover_s: float = setting(0.05, help="when the reference re-bases onto the measured angles, the old P "
                                "action fades out over this time constant instead of stepping (s; 0 = step)",
                                min=0.0, max=10.0)

    # -- safety
    path_tolerance_rad: float = setting(CORE.path_tolerance_rad, help="|reference - measured| beyond this while "
                                        "tracking aborts "
                                        "the trajectory and holds (0 = off)", min=0.0, max=10.0)
    state_position_tolerance_rad: float = setting(CORE.state_position_tolerance_rad, help="measured angles this "
                                                  "far beyond a joint limit "
                                                  "-> FAULT", min=0.0, max=1.0)
    state_velocity_fault_rad_s: float = setting(CORE.state_velocity_fault_rad_s,
                                                help="measured joint speed above this -> FAULT (2 x the "
                                                "trajectories' 0.8727 rad/s limit)", min=0.01, max=100.0)

    # -- reporting
    timing_record_path: Path | None = setting(None, help="write every tick's period, wake latency and compute "
                                              "time (µs) to this .npz when the controller stops (bench/control_jitter.py)")
    status_rate_hz: float = setting(50.0, help="controller/state publication rate (Hz)", min=0.1, max=500.0)
    reject_event_interval_s: float = setting(1.0, help="at most one reject event per code per this long",
                                             min=0.0, max=3600.0)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def __post_init__(self) -> None:
        if self.spin_tail_us * 1e-6 > self.period_s:
            raise ValueError(f"spin_tail_us {self.spin_tail_us} is longer than the period "
                             f"({self.period_s * 1e6:.0f} µs)")
        if self.clock == "realtime" and self.stale_timeout_s < self.period_s:
            raise ValueError(f"stale_timeout_s {self.stale_timeout_s} is shorter than one period")
