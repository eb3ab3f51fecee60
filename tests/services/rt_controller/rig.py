"""An in-process closed loop: the controller's own tick code against a pybullet Gen3, in lockstep.

`LockstepRig` drives `loop.ControlLoop.step` (decode, state machine, PID, encode:
exactly what the service runs) with RobotState bytes built from
`services.sim_robot.arm.SimArm`, and applies the RobotEffort bytes it returns
for 2 × 1 ms physics steps per 2 ms tick, as the lockstep sim does. No Zenoh,
no threads: deterministic and faster than real time. The "wall clock" handed to
the loop is the simulated time unless a test moves it on its own (staleness).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from curvvae.robot.gen3 import GEN3_LIMITS, HOME_Q_RAD
from curvvae_proto.messages import JointTrajectory, RobotEffort
from services.rt_controller.config import RtControllerSettings
from services.rt_controller.core import Controller
from services.rt_controller.dynamics import ArmDynamics
from services.rt_controller.inputs import Mailbox, TrajectoryIntake
from services.rt_controller.loop import ControlLoop
from services.rt_controller.main import build_loop, controller_config
from services.sim_robot.arm import SimArm

HOME = np.array(HOME_Q_RAD)
STEPS_PER_TICK = 2  # 2 × 1 ms physics per 2 ms control tick


def sine_trajectory(amplitude_rad: float = 0.3, duration_s: float = 6.4, n: int = 64,
                    signs=(1, -1, 1, -1, 1, -1, 1), start=HOME, trajectory_id: str = "sine") -> JointTrajectory:
    """n waypoints moving every joint through ±amplitude around `start` (one sine period), time-to-goal
    cumulative from the start: waypoint i at (i + 1) · duration / n."""
    t = np.arange(1, n + 1) * (duration_s / n)
    q = np.asarray(start)[None, :] + amplitude_rad * np.sin(2 * np.pi * t / duration_s)[:, None] * np.asarray(
        signs, dtype=float)[None, :]
    return JointTrajectory(trajectory_id=trajectory_id, q_rad=q, time_to_goal_s=t, stamp_s=0.0, seq=0)


def desired(traj: JointTrajectory, start_q: np.ndarray, t_rel: np.ndarray) -> np.ndarray:
    """The planned path: piecewise linear from `start_q` at 0 through each waypoint at its time-to-goal."""
    tt = np.concatenate([[0.0], traj.time_to_goal_s])
    qq = np.vstack([start_q[None, :], traj.q_rad])
    return np.stack([np.interp(t_rel, tt, qq[:, j]) for j in range(qq.shape[1])], axis=-1)


@dataclasses.dataclass
class Record:
    t_s: list = dataclasses.field(default_factory=list)
    q_rad: list = dataclasses.field(default_factory=list)  # measured, as sent to the controller
    q_cmd_rad: list = dataclasses.field(default_factory=list)
    tau_nm: list = dataclasses.field(default_factory=list)  # applied (decoded from the effort bytes)
    mode: list = dataclasses.field(default_factory=list)

    def arrays(self):
        return {k: np.array(v) for k, v in dataclasses.asdict(self).items()}


class LockstepRig:
    def __init__(self, settings: RtControllerSettings | None = None, q0_rad=HOME, kernel=None, **arm_options) -> None:
        """`kernel`: the controller's tick (default the C one, as the service builds it; oracle.LawKernel: the
        law in numpy)."""
        self.settings = s = settings or RtControllerSettings(clock="lockstep")
        if kernel is None:
            self.loop, self.intake = build_loop(s)
        else:
            mailbox = Mailbox()
            core = Controller(controller_config(s), ArmDynamics(s.robot.mount()), kernel)
            self.loop = ControlLoop(core, mailbox, clock=s.clock, resend_after_s=s.lockstep_resend_s)
            self.intake = TrajectoryIntake(GEN3_LIMITS, mailbox)
        self.core = self.loop.core
        self.arm = SimArm(q0_rad=q0_rad, **arm_options)
        self.seq = 0
        self.wall_s = 0.0  # what the loop believes the wall clock says
        self.record = Record()
        self.tau_nm = np.zeros(7)

    def close(self) -> None:
        self.arm.close()

    def __enter__(self) -> LockstepRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def t_s(self) -> float:
        return self.arm.sim_time_s

    def state_bytes(self) -> bytes:
        return self.arm.state().to_message(self.seq, self.arm.sim_time_s).encode()

    def send(self, traj: JointTrajectory):
        """What the service's housekeeping does with a trajectory payload."""
        return self.intake.receive(traj.encode())

    def tick(self, payload: bytes | None = None) -> bytes | None:
        """One lockstep round: the current state (or `payload`) in, the effort applied for 2 ms."""
        self.wall_s = max(self.wall_s, self.arm.sim_time_s)
        state = self.arm.state()
        out = self.loop.step(self.wall_s, payload if payload is not None else
                             state.to_message(self.seq, self.arm.sim_time_s).encode())
        if out is None:
            return None
        self.tau_nm = RobotEffort.decode(out).tau_nm
        r = self.record
        r.t_s.append(self.arm.sim_time_s)
        r.q_rad.append(state.q_rad)
        r.q_cmd_rad.append(self.core.q_ref_rad.copy())
        r.tau_nm.append(self.tau_nm)
        r.mode.append(self.core.mode)
        for _ in range(STEPS_PER_TICK):
            self.arm.step(self.tau_nm)
        self.seq += 1
        return out

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / (STEPS_PER_TICK * self.arm.dt_s)))):
            self.tick()
