"""Synthetic wire traffic of one execution, for the recorder's tests without a stack."""

from __future__ import annotations

import json

import numpy as np
from curvvae_proto.messages import ControllerState, Event, JointTrajectory, RobotEffort, RobotState

from curvvae.robot.gen3 import HOME_Q_RAD

Q0 = np.array(HOME_Q_RAD)


class Clock:
    def __init__(self) -> None:
        self.mono = 100.0
        self.wall = 1_798_000_000 * 10**9

    def wall_ns(self) -> int:
        return self.wall

    def mono_s(self) -> float:
        return self.mono

    def advance(self, dt: float) -> None:
        self.mono += dt
        self.wall += int(dt * 1e9)


def state(seq: int, t: float) -> RobotState:
    return RobotState(q_rad=Q0 + 1e-3 * seq, dq_rad_s=np.zeros(7), tau_nm=np.zeros(7),
                      tip_position_m=np.array([0.5, 0.0, 0.25 + 1e-5 * seq]), tip_quat_wxyz=np.array([1.0, 0, 0, 0]),
                      contacts=[], stamp_s=t, seq=seq)


def controller(seq: int, t: float, mode: str, progress: float, tid: str) -> ControllerState:
    z = np.zeros(7)
    return ControllerState(mode=mode, reason="test", trajectory_id=tid, progress=progress,
                           tracking_error_rad=np.full(7, 1e-3), q_cmd_rad=Q0, tau_cmd_nm=z, loop_period_us_p50=2000.0,
                           loop_period_us_p99=2100.0, loop_period_us_max=2500.0, overruns=0, stamp_s=t, seq=seq)


def event(seq: int, t: float, service: str, code: str, level: str = "info", **details) -> Event:
    return Event(service=service, code=code, level=level, message=code, stamp_s=t, seq=seq, details=details)


def trajectory(tid: str, t: float, n: int = 5) -> JointTrajectory:
    return JointTrajectory(trajectory_id=tid, q_rad=np.tile(Q0, (n, 1)) + np.linspace(0, 0.05, n)[:, None],
                           time_to_goal_s=np.linspace(0.5, 2.5, n), stamp_s=t, seq=1)


def execution(feed, clock: Clock, command_id: str = "c1", states: int = 600, gap_at: int | None = None,
              refuse: bool = False, trajectory_first: bool = False):
    """Feed one execution: a command, the planner's event, the trajectory, 500 Hz states and efforts while it
    tracks, the controller's status at 50 Hz, the hold; returns (sent messages by key)."""
    sent: dict[str, list] = {}

    def put(key, msg, raw=None, encoding="zenoh/bytes"):
        sent.setdefault(key, []).append(msg)
        feed(key, raw if raw is not None else msg.encode(), encoding if raw is not None else "application/msgpack",
             clock.wall_ns(), clock.mono_s())

    text = json.dumps({"latent": [0.1, -0.2, 0.3], "model": "curvvae", "id": command_id})
    put("fork/latent", None, text.encode())
    clock.advance(0.05)
    if refuse:
        put("events/planner", event(0, clock.mono, "planner", "busy", "warning", command_id=command_id))
        return sent
    if trajectory_first:  # the planner publishes the trajectory, then its event
        put("controller/trajectory", trajectory(command_id, clock.mono))
    put("events/planner", event(0, clock.mono, "planner", "trajectory_sent", trajectory_id=command_id,
                                command_id=command_id, strategy="learned", model="curvvae", latent=[0.1, -0.2, 0.3],
                                waypoints=5, n_approach=2, duration_s=2.5))
    if not trajectory_first:
        put("controller/trajectory", trajectory(command_id, clock.mono))
    for i in range(states):
        if gap_at is None or i != gap_at:
            put("robot/state", state(i, clock.mono))
            put("robot/effort", RobotEffort(tau_nm=np.zeros(7), stamp_s=clock.mono, seq=i))
        if i % 10 == 0:
            mode, progress = ("TRACKING", min(1.0, i / (states - 50))) if i < states - 50 else ("HOLD", 1.0)
            put("controller/state", controller(i // 10, clock.mono, mode, progress, command_id))
        clock.advance(0.002)
    return sent
