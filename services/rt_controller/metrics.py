"""Prometheus metrics of the realtime controller (names curvvae_rt_controller_<what>_<unit>).

Updated by the adapter's housekeeping (never inside a tick: prometheus_client
takes a lock per update), from the loop's ring buffers and counters. The loop
histograms have µs-resolution buckets around the 2 ms period.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Enum, Gauge, Histogram

from curvvae.robot.gen3 import JOINT_NAMES
from curvvae_proto.messages import CONTROLLER_MODES
from services.runtime.metrics import metric_name

_US = 1e-6
# wake-to-wake period of a 2 ms loop: fine around 2 ms, coarse out to the 4 ms "no period over" goal and beyond
PERIOD_BUCKETS_S = tuple(x * _US for x in (
    1000, 1500, 1800, 1900, 1950, 1980, 1990, 1995, 2000, 2005, 2010, 2020, 2050, 2100, 2200, 2500, 3000, 4000,
    6000, 10000, 20000))
# wake-up latency (wake - deadline) and tick compute time: µs to ms
LATENCY_BUCKETS_S = tuple(x * _US for x in (1, 2, 5, 10, 20, 50, 100, 200, 300, 500, 1000, 2000, 5000, 10000))
COMPUTE_BUCKETS_S = tuple(x * _US for x in (20, 50, 75, 100, 150, 200, 300, 500, 1000, 2000, 5000))


def _n(what: str, unit: str) -> str:
    return metric_name("rt_controller", what, unit)


class RtControllerMetrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.loop_period = Histogram(_n("loop_period", "seconds"), "Wake-to-wake time of the control loop",
                                     buckets=PERIOD_BUCKETS_S, registry=r)
        self.wake_latency = Histogram(_n("wake_latency", "seconds"), "Wake-up time minus deadline (realtime clock)",
                                      buckets=LATENCY_BUCKETS_S, registry=r)
        self.tick_compute = Histogram(_n("tick_compute", "seconds"), "Time from wake-up to effort published",
                                      buckets=COMPUTE_BUCKETS_S, registry=r)
        self.overruns = Counter(_n("overruns", "total"), "Ticks that ran past the next deadline", registry=r)
        self.missed_ticks = Counter(_n("missed_ticks", "total"), "Deadlines skipped entirely after an overrun",
                                    registry=r)
        self.tracking_error = Gauge(_n("tracking_error", "rad"), "Reference minus measured angle, per joint",
                                    ["joint"], registry=r)
        self.effort = Gauge(_n("effort", "nm"), "Applied (clipped) effort, per joint", ["joint"], registry=r)
        self.effort_saturated = Counter(_n("effort_saturated_ticks", "total"),
                                        "Ticks in which a joint's effort was clipped at its limit", ["joint"],
                                        registry=r)
        self.mode = Enum(_n("mode", "state"), "Controller mode", states=list(CONTROLLER_MODES), registry=r)
        self.watchdog_trips = Counter(_n("watchdog_trips", "total"), "Faults on stale robot state", registry=r)
        self.faults = Counter(_n("faults", "total"), "Entries into FAULT, by code", ["code"], registry=r)
        self.bad_messages = Counter(_n("bad_messages", "total"), "Input messages refused, by input and reason",
                                    ["input", "reason"], registry=r)
        self.trajectories = Counter(_n("trajectories", "total"), "Trajectories received, by outcome",
                                    ["outcome"], registry=r)
        self.states = Counter(_n("robot_states", "total"), "New robot states taken in", registry=r)
        self.resends = Counter(_n("lockstep_resends", "total"), "Efforts re-sent to an idle lockstep sim",
                               registry=r)
        self.ticks = Counter(_n("ticks", "total"), "Control ticks run", registry=r)
        # labelled children looked up once
        self.tracking_error_j = [self.tracking_error.labels(j) for j in JOINT_NAMES]
        self.effort_j = [self.effort.labels(j) for j in JOINT_NAMES]
        self.effort_saturated_j = [self.effort_saturated.labels(j) for j in JOINT_NAMES]
