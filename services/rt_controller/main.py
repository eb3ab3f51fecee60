"""curvvae-rt-controller: config -> dynamics -> state machine -> loop -> Zenoh adapter -> housekeeping. Wiring only."""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

from curvvae.native import NativeUnavailable
from curvvae.robot.gen3 import GEN3_LIMITS
from services.runtime.config import load_settings
from services.runtime.lifecycle import Service, StartupError, run_service

from .adapter import RtControllerAdapter
from .config import RtControllerSettings
from .core import Controller, ControllerConfig
from .dynamics import ArmDynamics
from .inputs import Mailbox, TrajectoryIntake
from .loop import ControlLoop
from .metrics import RtControllerMetrics
from .pid import PidGains
from services.runtime import realtime

log = logging.getLogger("curvvae.rt_controller")

_HOUSEKEEPING_S = 0.005  # how often the main thread runs intake, events, status and metrics


def controller_config(s: RtControllerSettings) -> ControllerConfig:
    """The state machine's configuration from the service settings."""
    gains = PidGains(s.kp_per_s2, s.ki_per_s3, s.kd_per_s, s.i_limit_rad_s2, GEN3_LIMITS.effort_nm,
                     s.velocity_feedforward, handover_s=s.handover_s, feedforward_filter_s=s.feedforward_filter_s)
    return ControllerConfig(
        gains=gains, limits=GEN3_LIMITS, period_s=s.period_s,
        stale_timeout_s=s.lockstep_stale_timeout_s if s.clock == "lockstep" else s.stale_timeout_s,
        path_tolerance_rad=s.path_tolerance_rad, state_position_tolerance_rad=s.state_position_tolerance_rad,
        state_velocity_fault_rad_s=s.state_velocity_fault_rad_s)


def build_loop(s: RtControllerSettings) -> tuple[ControlLoop, TrajectoryIntake]:
    """The controller without its network: the loop (state machine inside) and the trajectory intake."""
    mailbox = Mailbox()
    try:
        core = Controller(controller_config(s), ArmDynamics(s.robot.mount()))
    except NativeUnavailable as e:  # the tick's C module is not built: refuse to start, naming it
        raise StartupError(str(e)) from None
    loop = ControlLoop(core, mailbox, clock=s.clock, resend_after_s=s.lockstep_resend_s)
    return loop, TrajectoryIntake(GEN3_LIMITS, mailbox)


def _run(argv: Sequence[str] | None) -> int:
    settings = load_settings(RtControllerSettings, argv)
    loop, intake = build_loop(settings)
    adapter: RtControllerAdapter | None = None
    for warning in realtime.apply(settings.io_rt_priority):  # before the session: Zenoh's threads inherit it
        log.warning("%s", warning)
    with realtime.keep_awake(settings.keep_cpu_awake, settings.cpu_affinity) as awake, \
            Service(settings, healthy=lambda: adapter is not None and adapter.healthy()) as svc:
        for warning in awake.warnings:
            log.warning("%s", warning)
        metrics = RtControllerMetrics(svc.metrics.registry)
        adapter = RtControllerAdapter(svc.session, loop, intake, svc.events, metrics, settings, svc.keys)
        previous = realtime.set_switch_interval(settings.gil_switch_interval_us * 1e-6)
        try:
            adapter.start()
            log.info("%s loop at %.0f Hz (%s clock); metrics at %s", settings.name, settings.rate_hz,
                     settings.clock, svc.metrics.url)
            while svc.should_run():
                adapter.wait_idle(_HOUSEKEEPING_S)  # right after a tick: out of the next one's way
                adapter.service()
                if adapter.crashed is not None:
                    svc.events.fault("loop_crashed", f"the control loop stopped: {adapter.crashed!r}; "
                                     "no efforts are published")
                    return 1
        finally:
            adapter.close()  # stops the loop (no more efforts: the robot's own watchdog brakes) and undeclares
            realtime.set_switch_interval(previous)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(_run, argv, prog="curvvae-rt-controller")


if __name__ == "__main__":
    sys.exit(main())
