"""The simulated Gen3: pybullet physics under torque control, and the two loops that drive it.

`SimArm` owns one pybullet DIRECT client (its own physicsClientId, so several
arms can live in one process): the arm with gripper and fork from
`curvvae.robot.gen3` (fixed base at the world origin, so world = base frame,
inertias from the URDF), gravity, a fixed time step, and a static table, plate
and banana slice. Torque control: pybullet's default velocity motors are
switched off (VELOCITY_CONTROL with force 0) before any TORQUE_CONTROL, so a
zero effort really lets the arm fall. Each joint has a small viscous damping
(settings: joint_damping_nm_s_rad) and no Coulomb friction; pybullet's
world-space link damping (0.04 by default) is switched off because no real
joint has it.

The brake (free mode only, see `FreeRunner`): when efforts stop, position motors
hold every joint at the angle it had when the brake engaged, with up to
`brake_torque_scale` × the joint's effort limit, like the Gen3's safety stop.
The next effort releases it (velocity motors back to force 0). While braked the
reported `tau_nm` is the brake's holding torque.

`FreeRunner` steps in real time with absolute deadlines on CLOCK_MONOTONIC and
applies the latest effort; `LockstepRunner` advances a fixed number of steps per
effort message and is deterministic. Both publish through a callable, so this
module never imports zenoh; the adapter supplies the callable. Every pybullet
call goes through `SimArm`, under its lock, so a snapshot rendered from a
network thread never races a physics step.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import json
import logging
import math
import os
import select
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pybullet

from curvvae.robot.gen3 import BASE_FRAME, GEN3_LIMITS, JOINT_NAMES, N_JOINTS, TIP_FRAME, ForkMount, write_urdf
from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import RobotState
from services.runtime.events import RejectLimiter

from .config import CameraSettings, SceneSettings

log = logging.getLogger("curvvae.sim_robot")

__all__ = [
    "ArmState", "EffortInbox", "FreeRunner", "LockstepRunner", "LoopStats", "Recorder",
    "STEP_TIME_BUCKETS_S", "SimArm", "SimError", "SnapshotRenderer", "load_recording", "png_bytes",
]

_COLOURS = {"table": (0.55, 0.4, 0.25, 1.0), "plate": (0.95, 0.95, 0.95, 1.0), "banana": (0.98, 0.9, 0.55, 1.0)}

# Physics step compute time: ~20 µs is normal for this arm; a stall shows in the top buckets.
STEP_TIME_BUCKETS_S = (10e-6, 20e-6, 30e-6, 50e-6, 75e-6, 100e-6, 150e-6, 250e-6, 500e-6, 1e-3, 2.5e-3, 10e-3)


class SimError(RuntimeError):
    """The simulation cannot do what was asked (bad effort shape, non-finite values, broken URDF)."""


# ----------------------------------------------------------------------------------------------- images


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bytes(rgb: np.ndarray) -> bytes:
    """Encode an (H, W, 3) uint8 image as an 8-bit RGB PNG (no filtering, zlib level 6)."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    h, w, _ = rgb.shape
    rows = np.zeros((h, 1 + 3 * w), np.uint8)  # (H, 1 + 3W): filter byte 0 ("none") then the row
    rows[:, 1:] = rgb.reshape(h, 3 * w)
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8 bits, colour type 2 (RGB), deflate, no interlace
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header) + _png_chunk(b"IDAT", zlib.compress(rows.tobytes(), 6))
            + _png_chunk(b"IEND", b""))


# ------------------------------------------------------------------------------------------------ state


@dataclasses.dataclass(frozen=True)
class ArmState:
    """One read-out of the arm. Arrays are fresh (7,), (3,), (4,) float64; the base frame is the world frame."""

    sim_time_s: float
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tau_nm: np.ndarray  # applied: the saturated command, or the brake's holding torque while braked
    tip_position_m: np.ndarray
    tip_quat_wxyz: np.ndarray  # unit, w >= 0
    contacts: tuple[str, ...]  # robot links touching anything, sorted
    braking: bool

    def to_message(self, seq: int, stamp_s: float) -> RobotState:
        """The wire message; raises SimError if physics produced something the contract refuses (e.g. NaN)."""
        try:
            return RobotState(q_rad=self.q_rad, dq_rad_s=self.dq_rad_s, tau_nm=self.tau_nm,
                              tip_position_m=self.tip_position_m, tip_quat_wxyz=self.tip_quat_wxyz,
                              contacts=list(self.contacts), stamp_s=stamp_s, seq=seq)
        except ProtoError as e:
            raise SimError(f"the simulated state is not a valid RobotState (did physics blow up?): {e}") from None


# -------------------------------------------------------------------------------------------------- arm


class SimArm:
    """The pybullet arm and scene. Use as a context manager (or call `close`); every method is thread-safe."""

    def __init__(
        self,
        *,
        mount: ForkMount = ForkMount(),
        q0_rad: Sequence[float],
        physics_hz: int = 1000,
        scene: SceneSettings = SceneSettings(),
        camera: CameraSettings = CameraSettings(),
        joint_damping_nm_s_rad: float = 0.05,
        brake_torque_scale: float = 4.0,
    ) -> None:
        self.dt_s = 1.0 / physics_hz
        self.camera = camera
        self.effort_limit_nm = np.asarray(GEN3_LIMITS.effort_nm, dtype=np.float64)  # (7,)
        self._brake_force = (self.effort_limit_nm * brake_torque_scale).tolist()
        self.lock = threading.Lock()
        self.saturations = np.zeros(N_JOINTS, dtype=np.int64)  # physics steps with joint i clipped
        self.steps = 0  # since the last reset; sim time = steps * dt_s
        self.braking = False
        self._tau = np.zeros(N_JOINTS)  # last applied effort
        self._q0 = self._check_q(q0_rad)
        self._client = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            raise SimError("pybullet could not start a DIRECT physics client")
        try:
            self._build(mount, physics_hz, scene, joint_damping_nm_s_rad)
        except BaseException:
            pybullet.disconnect(self._client)
            raise
        self.reset(self._q0)

    # -- building

    def _build(self, mount: ForkMount, physics_hz: int, scene: SceneSettings, damping: float) -> None:
        c = self._client
        pybullet.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        pybullet.setPhysicsEngineParameter(fixedTimeStep=1.0 / physics_hz, numSubSteps=0, deterministicOverlappingPairs=1,
                                           physicsClientId=c)
        with tempfile.TemporaryDirectory(prefix="curvvae_sim_") as tmp:
            path = write_urdf(mount, directory=tmp)  # pybullet loads files only; it reads it once, here
            self.body = pybullet.loadURDF(str(path), basePosition=(0, 0, 0), useFixedBase=True,
                                          flags=pybullet.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        if self.body < 0:
            raise SimError(f"pybullet could not load the arm's URDF ({path.name})")
        joints, self.link_names = {}, {-1: BASE_FRAME}
        for j in range(pybullet.getNumJoints(self.body, physicsClientId=c)):
            info = pybullet.getJointInfo(self.body, j, physicsClientId=c)
            joints[info[1].decode()] = j
            self.link_names[j] = info[12].decode()
        missing = [n for n in JOINT_NAMES if n not in joints]
        if missing or TIP_FRAME not in self.link_names.values():
            raise SimError(f"the URDF lacks joints {missing} or the {TIP_FRAME!r} link")
        self.joints = [joints[n] for n in JOINT_NAMES]
        self.tip_link = next(j for j, n in self.link_names.items() if n == TIP_FRAME)
        for link in self.link_names:
            pybullet.changeDynamics(self.body, link, linearDamping=0.0, angularDamping=0.0,
                                    jointDamping=damping if link in self.joints else 0.0, physicsClientId=c)
        self._add_scene(scene)

    def _add_scene(self, s: SceneSettings) -> None:
        tx, ty, tz = s.table_xyz_m
        lx, ly, lz = s.table_size_m
        self.scene_bodies = {
            "table": self._static_box((lx / 2, ly / 2, lz / 2), (tx, ty, tz - lz / 2), _COLOURS["table"]),
            "plate": self._static_cylinder(s.plate_radius_m, s.plate_height_m, s.plate_xyz_m, _COLOURS["plate"]),
            "banana": self._static_cylinder(s.banana_radius_m, s.banana_height_m, s.banana_xyz_m, _COLOURS["banana"]),
        }
        # The fork skewers the slice: a rigid static cylinder would instead stop the prongs dead (the
        # slice's top is above the learned motion's lowest point), so the arm never collides with it.
        for link in [-1, *self.link_names]:
            pybullet.setCollisionFilterPair(self.body, self.scene_bodies["banana"], link, -1, 0,
                                            physicsClientId=self._client)

    def _static_box(self, half, centre, rgba) -> int:
        c = self._client
        col = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=c)
        return pybullet.createMultiBody(0.0, col, vis, basePosition=centre, physicsClientId=c)

    def _static_cylinder(self, radius, height, bottom_xyz, rgba) -> int:
        c = self._client
        col = pybullet.createCollisionShape(pybullet.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=c)
        vis = pybullet.createVisualShape(pybullet.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=rgba,
                                         physicsClientId=c)
        x, y, z = bottom_xyz
        return pybullet.createMultiBody(0.0, col, vis, basePosition=(x, y, z + height / 2), physicsClientId=c)

    @staticmethod
    def _check_q(q_rad: Sequence[float]) -> np.ndarray:
        q = np.array(q_rad, dtype=np.float64)
        if q.shape != (N_JOINTS,) or not np.isfinite(q).all():
            raise SimError(f"expected {N_JOINTS} finite joint angles, got {q_rad!r}")
        return q

    # -- driving

    @property
    def sim_time_s(self) -> float:
        return self.steps * self.dt_s

    def reset(self, q_rad: Sequence[float] | None = None) -> None:
        """Put the arm at rest at `q_rad` (default: the initial pose), brake off, effort 0, sim time 0."""
        q = self._q0 if q_rad is None else self._check_q(q_rad)
        with self.lock:
            c = self._client
            for j, qi in zip(self.joints, q):
                pybullet.resetJointState(self.body, j, float(qi), 0.0, physicsClientId=c)
            self._motors_off()
            self.braking = False
            self._tau[:] = 0.0
            self.steps = 0

    def _motors_off(self) -> None:
        # pybullet's default velocity motors would otherwise hold every joint; force 0 turns them off
        pybullet.setJointMotorControlArray(self.body, self.joints, pybullet.VELOCITY_CONTROL,
                                           targetVelocities=[0.0] * N_JOINTS, forces=[0.0] * N_JOINTS,
                                           physicsClientId=self._client)

    def step(self, tau_nm: np.ndarray) -> np.ndarray:
        """One physics step applying `tau_nm` (7,) saturated at the effort limits; releases the brake first.

        Returns the applied effort (a copy). Raises SimError, applying nothing, for a wrong shape or a
        non-finite value.
        """
        try:
            tau = np.asarray(tau_nm, dtype=np.float64)
        except (TypeError, ValueError):
            tau = np.empty(0)
        if tau.shape != (N_JOINTS,) or not np.isfinite(tau).all():
            raise SimError(f"expected {N_JOINTS} finite efforts (N·m), got {tau_nm!r}")
        limit = self.effort_limit_nm
        with self.lock:
            if self.braking:
                self._motors_off()
                self.braking = False
            clipped = np.abs(tau) > limit
            if clipped.any():
                self.saturations += clipped
                tau = np.clip(tau, -limit, limit)
            self._tau[:] = tau
            pybullet.setJointMotorControlArray(self.body, self.joints, pybullet.TORQUE_CONTROL, forces=self._tau,
                                               physicsClientId=self._client)
            pybullet.stepSimulation(physicsClientId=self._client)
            self.steps += 1
        return self._tau.copy()

    def step_braked(self) -> bool:
        """One physics step with the brake holding; engages it at the current angles first. True if it engaged."""
        with self.lock:
            c = self._client
            engaged = not self.braking
            if engaged:
                q = [s[0] for s in pybullet.getJointStates(self.body, self.joints, physicsClientId=c)]
                pybullet.setJointMotorControlArray(self.body, self.joints, pybullet.POSITION_CONTROL,
                                                   targetPositions=q, targetVelocities=[0.0] * N_JOINTS,
                                                   forces=self._brake_force, physicsClientId=c)
                self.braking = True
            pybullet.stepSimulation(physicsClientId=c)
            self.steps += 1
        return engaged

    def state(self) -> ArmState:
        """Read q, dq, the applied effort, the fork tip's pose and the links in contact."""
        with self.lock:
            c = self._client
            js = pybullet.getJointStates(self.body, self.joints, physicsClientId=c)
            tip = pybullet.getLinkState(self.body, self.tip_link, computeForwardKinematics=True, physicsClientId=c)
            touching = {self.link_names[p[3]] for p in pybullet.getContactPoints(bodyA=self.body, physicsClientId=c)
                        if p[8] <= 0.0}  # contactDistance <= 0: touching or penetrating
            braking, t = self.braking, self.sim_time_s
            tau = np.array([s[3] for s in js]) if braking else self._tau.copy()
        x, y, z, w = tip[5]  # worldLinkFrameOrientation, xyzw
        quat = np.array([w, x, y, z])
        quat /= math.sqrt(float(quat @ quat))
        if quat[0] < 0:
            quat = -quat
        return ArmState(sim_time_s=t, q_rad=np.array([s[0] for s in js]), dq_rad_s=np.array([s[1] for s in js]),
                        tau_nm=tau, tip_position_m=np.array(tip[4]), tip_quat_wxyz=quat,
                        contacts=tuple(sorted(touching)), braking=braking)

    def snapshot_png(self, width_px: int | None = None, height_px: int | None = None) -> bytes:
        """Render the scene headless from the configured camera and return PNG bytes (tens of ms)."""
        cam = self.camera
        w = cam.width_px if width_px is None else int(width_px)
        h = cam.height_px if height_px is None else int(height_px)
        if not (1 <= w <= 4096 and 1 <= h <= 4096):
            raise SimError(f"snapshot size {w}x{h} px is outside 1..4096")
        with self.lock:
            c = self._client
            view = pybullet.computeViewMatrixFromYawPitchRoll(cam.target_m, cam.distance_m, cam.yaw_deg, cam.pitch_deg,
                                                              0.0, 2, physicsClientId=c)
            proj = pybullet.computeProjectionMatrixFOV(cam.fov_deg, w / h, 0.02, 20.0, physicsClientId=c)
            _, _, rgba, _, _ = pybullet.getCameraImage(w, h, view, proj, renderer=pybullet.ER_TINY_RENDERER,
                                                       physicsClientId=c)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3]
        return png_bytes(np.ascontiguousarray(rgb))

    def close(self) -> None:
        with self.lock:
            if self._client >= 0:
                pybullet.disconnect(self._client)
                self._client = -1

    def __enter__(self) -> SimArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------------- snapshots


class _RendererExited(SimError):
    pass


class SnapshotRenderer:
    """Renders snapshots in a child process (`services.sim_robot.render`) that holds its own copy of the scene.

    pybullet keeps the GIL for a whole render (6 ms at 320x240, ~40 ms at 640x480), so rendering in the
    sim's process would stall its physics loop, and a controller watching for stale state would fault.
    The child gets only the joint angles (the rest of the scene is static) and answers with PNG bytes;
    waiting for it releases the GIL. A dead child is restarted on the next request. Thread-safe.
    """

    def __init__(self, *, mount: ForkMount, scene: SceneSettings, camera: CameraSettings,
                 timeout_s: float = 10.0) -> None:
        from . import render  # the protocol's structs; importing it starts nothing

        self._request, self._head = render.REQUEST, render.REPLY_HEAD
        self.camera, self.timeout_s = camera, timeout_s
        self._spec = json.dumps({"mount": dataclasses.asdict(mount), "scene": dataclasses.asdict(scene),
                                 "camera": dataclasses.asdict(camera)})
        self._lock = threading.Lock()
        self._proc: subprocess.Popen | None = None
        self._start()

    def _start(self) -> None:
        # stderr is inherited: the child's problems land in the sim's log
        self._proc = subprocess.Popen([sys.executable, "-m", "services.sim_robot.render", self._spec],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)

    def render(self, q_rad: Sequence[float], width_px: int | None = None, height_px: int | None = None) -> bytes:
        """PNG bytes of the scene with the arm at `q_rad`. Raises SimError (bad size, renderer failure, timeout)."""
        w = self.camera.width_px if width_px is None else int(width_px)
        h = self.camera.height_px if height_px is None else int(height_px)
        q = SimArm._check_q(q_rad)
        if not (1 <= w <= 4096 and 1 <= h <= 4096):
            raise SimError(f"snapshot size {w}x{h} px is outside 1..4096")
        request = self._request.pack(*q.tolist(), w, h)
        with self._lock:
            for attempt in (1, 2):  # a child found dead is replaced and asked once more; a slow one is not
                if self._proc is None or self._proc.poll() is not None:
                    log.warning("snapshot renderer is not running; starting it")
                    self._start()
                deadline = time.monotonic() + self.timeout_s
                try:
                    self._proc.stdin.write(request)
                    status, n = self._head.unpack(self._read(self._head.size, deadline))
                    payload = self._read(n, deadline)
                    break
                except (OSError, _RendererExited) as e:
                    self._kill()
                    if attempt == 2:
                        raise SimError(f"snapshot renderer failed: {e}") from None
                except SimError as e:
                    self._kill()
                    raise SimError(f"snapshot renderer failed: {e}") from None
        if status != 0:
            raise SimError(f"snapshot renderer: {payload.decode(errors='replace')}")
        return payload

    def _read(self, n: int, deadline: float) -> bytes:
        fd = self._proc.stdout.fileno()
        parts, have = [], 0
        while have < n:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not select.select([fd], [], [], remaining)[0]:
                raise SimError(f"no answer within {self.timeout_s} s")
            chunk = os.read(fd, n - have)
            if not chunk:
                raise _RendererExited(f"it exited (code {self._proc.wait()})")
            parts.append(chunk)
            have += len(chunk)
        return b"".join(parts)

    def _kill(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait()
            self._proc = None

    def close(self) -> None:
        with self._lock:
            if self._proc is not None:
                self._proc.stdin.close()  # the child exits on end of input
                try:
                    self._proc.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait()
                self._proc.stdout.close()
                self._proc = None

    def __enter__(self) -> SnapshotRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------------- recording


class Recorder:
    """Keeps one row per published state (t, q, dq, tau, tip pose) and writes them to an .npz for plots.

    Rows go into preallocated blocks, so recording a long run never copies what it already has.
    """

    _BLOCK = 4096
    _COLUMNS = (("t_s", ()), ("q_rad", (N_JOINTS,)), ("dq_rad_s", (N_JOINTS,)), ("tau_nm", (N_JOINTS,)),
                ("tip_position_m", (3,)), ("tip_quat_wxyz", (4,)))

    def __init__(self, max_rows: int) -> None:
        self.max_rows = max_rows
        self.rows = 0
        self.full = False
        self._blocks: list[dict[str, np.ndarray]] = []

    def append(self, t_s: float, state: ArmState) -> None:
        if self.rows >= self.max_rows:
            self.full = True
            return
        i = self.rows % self._BLOCK
        if i == 0:
            self._blocks.append({name: np.empty((self._BLOCK, *shape)) for name, shape in self._COLUMNS})
        b = self._blocks[-1]
        b["t_s"][i] = t_s
        b["q_rad"][i] = state.q_rad
        b["dq_rad_s"][i] = state.dq_rad_s
        b["tau_nm"][i] = state.tau_nm
        b["tip_position_m"][i] = state.tip_position_m
        b["tip_quat_wxyz"][i] = state.tip_quat_wxyz
        self.rows += 1

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for name, shape in self._COLUMNS:
            parts = [b[name] for b in self._blocks]
            out[name] = np.concatenate(parts)[: self.rows] if parts else np.empty((0, *shape))
        return out

    def save(self, path: str | Path, **meta: str | float | int) -> Path:
        """Write `path` (.npz, plain arrays only: `np.load(path)` needs no pickle). `meta` become 0-d arrays."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = self.arrays()
        arrays["joint_names"] = np.array(JOINT_NAMES)
        for k, v in meta.items():
            arrays[k] = np.array(v)
        tmp = path.with_name(path.name + ".part")
        with open(tmp, "wb") as f:  # an open file: np.savez would add ".npz" to a name without it
            np.savez(f, **arrays)
        tmp.replace(path)
        return path


def load_recording(path: str | Path) -> dict[str, np.ndarray]:
    """Read a recording written by `Recorder.save` (never unpickles)."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# ---------------------------------------------------------------------------------- network hand-over


@dataclasses.dataclass(frozen=True)
class Effort:
    tau_nm: np.ndarray  # (7,), read-only
    seq: int
    arrival_s: float  # time.monotonic() when it was handed over


class EffortInbox:
    """Hands validated efforts from network threads to the physics loop.

    Free mode reads `latest()` (latest wins, lock-free for the reader). Lockstep (`fifo=True`) takes
    every effort in order with `next()`; a publisher far faster than the sim overflows `capacity`
    and the oldest are dropped (counted).
    """

    def __init__(self, *, fifo: bool, capacity: int = 256, clock: Callable[[], float] = time.monotonic) -> None:
        self.fifo, self.capacity, self._clock = fifo, capacity, clock
        self._cond = threading.Condition()
        self._queue: collections.deque[Effort] = collections.deque()
        self._latest: Effort | None = None
        self.received = 0
        self.dropped = 0

    def put(self, tau_nm: np.ndarray, seq: int) -> None:
        effort = Effort(tau_nm, seq, self._clock())
        with self._cond:
            self._latest = effort  # one reference store: the free loop reads it without the lock
            self.received += 1
            if self.fifo:
                if len(self._queue) >= self.capacity:
                    self._queue.popleft()
                    self.dropped += 1
                self._queue.append(effort)
                self._cond.notify()

    def latest(self) -> Effort | None:
        return self._latest

    def next(self, timeout_s: float) -> Effort | None:
        """The oldest effort not yet taken, waiting up to `timeout_s`; None if none came."""
        with self._cond:
            if not self._queue and not self._cond.wait_for(lambda: self._queue, timeout_s):
                return None
            return self._queue.popleft()


# ---------------------------------------------------------------------------------------------- loops


class LoopStats:
    """What the physics loop counts; written only by the loop (plain ints), read by the metrics at scrape time."""

    def __init__(self, buckets_s: Sequence[float] = STEP_TIME_BUCKETS_S) -> None:
        self.buckets_s = tuple(buckets_s)
        self.step_counts = [0] * (len(self.buckets_s) + 1)  # per bucket, the last one is +Inf (not cumulative)
        self.step_time_sum_s = 0.0
        self.steps = 0
        self.late_steps = 0
        self.skipped_steps = 0
        self.states_published = 0
        self.brake_engagements = 0
        self.braking = False
        self.real_time_factor = 0.0
        self.sim_time_s = 0.0
        self.heartbeat_s = time.monotonic()  # last loop iteration: the systemd watchdog's health check

    def observe_step(self, seconds: float) -> None:
        self.step_counts[bisect.bisect_left(self.buckets_s, seconds)] += 1
        self.step_time_sum_s += seconds
        self.steps += 1


class _RealTimeFactor:
    """Simulated seconds per wall second over the current window (0.1 s to `window_s` long)."""

    def __init__(self, stats: LoopStats, window_s: float = 1.0, min_window_s: float = 0.1) -> None:
        self.stats, self.window_s, self.min_window_s = stats, window_s, min_window_s
        self._wall0 = time.monotonic()
        self._sim0 = 0.0

    def update(self, now: float, sim_time_s: float) -> None:
        self.stats.sim_time_s = sim_time_s
        elapsed = now - self._wall0
        if elapsed >= self.min_window_s:
            self.stats.real_time_factor = (sim_time_s - self._sim0) / elapsed
            if elapsed >= self.window_s:
                self._wall0, self._sim0 = now, sim_time_s


class _Runner:
    """What both loops share: stepping with timing, publishing with recording."""

    def __init__(self, arm: SimArm, inbox: EffortInbox, publish: Callable[[RobotState], None], *,
                 steps_per_state: int, stats: LoopStats | None = None, recorder: Recorder | None = None,
                 events: Any = None) -> None:
        self.arm, self.inbox, self.publish = arm, inbox, publish
        self.steps_per_state = steps_per_state
        self.stats = stats or LoopStats()
        self.recorder = recorder
        self.events = events
        self.seq = 0  # of the next new state
        self._rtf = _RealTimeFactor(self.stats)  # restarted when a loop starts
        self._limiter = RejectLimiter(1.0)

    def _timed_step(self, tau: np.ndarray | None) -> bool:
        """One physics step (brake held when `tau` is None). True if the brake engaged on this step."""
        t0 = time.perf_counter()
        engaged = False
        if tau is None:
            engaged = self.arm.step_braked()
        else:
            self.arm.step(tau)
        self.stats.observe_step(time.perf_counter() - t0)
        return engaged

    def _publish_new(self, stamp_s: float) -> RobotState:
        state = self.arm.state()
        msg = state.to_message(self.seq, stamp_s)
        self.seq += 1
        self.publish(msg)
        self.stats.states_published += 1
        if self.recorder is not None:
            self.recorder.append(stamp_s, state)
        return msg


class LockstepRunner(_Runner):
    """Each effort message: apply it for `steps_per_state` physics steps, then publish RobotState seq + 1.

    Stamps are simulated time (s since start). The first state (seq 0, stamp 0) is published at once;
    while no effort comes, the latest state is re-sent unchanged every `republish_s`, so a controller
    that starts later can begin. Runs as fast as the messages allow; the same efforts give the same states.
    """

    def __init__(self, *args: Any, republish_s: float = 0.05, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.republish_s = republish_s

    def run(self, stop: threading.Event) -> None:
        self._rtf = _RealTimeFactor(self.stats)
        last = self._publish_new(self.arm.sim_time_s)
        while not stop.is_set():
            now = time.monotonic()
            self.stats.heartbeat_s = now
            self._rtf.update(now, self.arm.sim_time_s)
            effort = self.inbox.next(self.republish_s)
            if effort is None:
                self.publish(last)  # same seq, same stamp: the controller has either seen it or needs it
                continue
            for _ in range(self.steps_per_state):
                self._timed_step(effort.tau_nm)
            last = self._publish_new(self.arm.sim_time_s)


class FreeRunner(_Runner):
    """Real time: one physics step per 1/physics_hz on absolute CLOCK_MONOTONIC deadlines, latest effort wins.

    Sleeps to `spin_s` before each deadline, then spins. A step that starts more than half a period
    late counts as late; more than `max_lag_steps` behind, the schedule re-anchors (those steps are
    skipped, sim time falls behind wall time and the real-time factor shows it). With no effort for
    `effort_timeout_s` (and from the start until the first one) the brake holds the arm.
    States are published every `steps_per_state` steps, stamped with time.monotonic().
    """

    def __init__(self, *args: Any, effort_timeout_s: float = 0.05, spin_s: float = 150e-6,
                 max_lag_steps: int = 50, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.effort_timeout_s, self.spin_s, self.max_lag_steps = effort_timeout_s, spin_s, max_lag_steps

    def run(self, stop: threading.Event) -> None:
        dt = self.arm.dt_s
        stats, inbox = self.stats, self.inbox
        started = False  # the brake holds the initial pose until the first effort; that is not an engagement
        log.info("free running at %.0f Hz; holding the initial pose until the first effort", 1.0 / dt)
        self._publish_new(time.monotonic())
        start = time.monotonic()
        self._rtf = _RealTimeFactor(self.stats)
        k = 1  # index of the next step on the schedule: its deadline is start + k * dt
        while not stop.is_set():
            deadline = start + k * dt
            now = _sleep_until(deadline, self.spin_s)
            lag = now - deadline
            if lag > 0.5 * dt:
                stats.late_steps += 1
                if lag > self.max_lag_steps * dt:
                    skip = int(lag / dt)
                    stats.skipped_steps += skip
                    k += skip
            k += 1
            stats.heartbeat_s = now
            effort = inbox.latest()
            if effort is not None and now - effort.arrival_s <= self.effort_timeout_s:
                if self.arm.braking:
                    self._event("accept", "brake_released", "efforts arrive: brake released, torque control")
                started = True
                self._timed_step(effort.tau_nm)
            elif self._timed_step(None) and started:
                stats.brake_engagements += 1
                age = f"{(now - effort.arrival_s) * 1e3:.0f} ms" if effort is not None else "ever"
                self._event("fault", "brake_engaged",
                            f"no effort for {age} (timeout {self.effort_timeout_s * 1e3:.0f} ms): "
                            "the brake holds the joints where they are", timeout_s=self.effort_timeout_s)
            stats.braking = self.arm.braking
            if self.arm.steps % self.steps_per_state == 0:
                self._publish_new(time.monotonic())
            self._rtf.update(now, self.arm.sim_time_s)

    def _event(self, level: str, code: str, message: str, **details: Any) -> None:
        # a flapping controller must not flood the event stream: at most one per code per second
        n = self._limiter.offer(code)
        if n is not None and self.events is not None:
            getattr(self.events, level)(code, message if n == 1 else f"{message} ({n} since the last report)",
                                        count=n, **details)


def _sleep_until(deadline: float, spin_s: float) -> float:
    """Sleep until `spin_s` before `deadline`, then spin to it; returns the time actually reached."""
    now = time.monotonic()
    if deadline - now > spin_s:
        time.sleep(deadline - now - spin_s)
    now = time.monotonic()
    while now < deadline:
        now = time.monotonic()
    return now
