"""The messages of the wire contract: one declaration per field (name, unit, kind, default).

Each class is a frozen dataclass; constructing one validates it, ``encode()``
writes msgpack and ``decode(bytes)`` reads and validates it (the codec package).
Float arrays are read-only float64 ndarrays on the Python side; use
``dataclasses.replace`` to derive a changed message.

Units are in field names (``_s``, ``_rad``, ``_rad_s``, ``_nm``, ``_m``, ``_us``).
``stamp_s`` is always monotonic time (``time.monotonic()`` of the sender), never
wall-clock; ``seq`` counts the sender's messages on that stream from 0.

This module must never hold behaviour beyond validation: no I/O, no zenoh,
no defaults that depend on the environment.
"""

from __future__ import annotations

import struct
from typing import Any, ClassVar

import numpy as np

from .codec import Bool, Bytes, Float, Floats, Int, Json, ListOf, Message, Record, Str, message, wire
from .keys import NAME_PATTERN

__all__ = [
    "N_JOINTS", "ERROR_CODES", "EVENT_LEVELS", "CONTROLLER_MODES", "LATENT_STATS_SOURCES",
    "TrajectoryRequest", "TrajectoryReply", "ModelInfo", "ModelList", "ErrorReply", "Event",
    "LatentCommand", "JointTrajectory", "ControllerState", "RobotEffort", "RobotState", "SnapshotRequest",
    "Snapshot", "PlanReply", "LatentSearchRequest", "LatentSearchReply", "FeasibilityRequest", "FeasibilityReply",
    "FEASIBILITY_PLANNED", "HoldCommand", "MESSAGES", "FLAG_OUTSIDE_DISTRIBUTION", "FLAG_OUTSIDE_PRIOR",
    "FLAG_OUTSIDE_RANGE", "OUT_OF_DISTRIBUTION_FLAGS", "BaselineCommand",
    "PLATE_PRESETS", "PLATE_CUSTOM", "FoodPlaceRequest", "FoodState",
    "TRIAL_STEPS", "TRIAL_ANSWERS", "TRIAL_ANSWER_SOURCES", "TrialPrompt", "TrialAnswer",
    "MAX_LATENTS", "WAYPOINTS_RANGE", "N_WAYPOINTS", "DURATION_S_DEFAULT", "SEARCH_TILT_TOL_DEG",
    "SEARCH_AZIMUTH_TOL_DEG", "SEARCH_LEVEL_TOL_DEG", "SEARCH_BOUND", "SNAPSHOT_MIN_PX", "SNAPSHOT_DEFAULT_PX",
    "SNAPSHOT_MAX_PX", "FOOD_JITTER_MAX_M", "DEFAULT_MODEL",
]

N_JOINTS = 7  # Kinova Gen3, 7 DoF
ERROR_CODES = ("bad_request", "unknown_model", "internal")  # the known ones; codes are open-ended
EVENT_LEVELS = ("info", "warning", "error")
CONTROLLER_MODES = ("IDLE", "TRACKING", "HOLD", "FAULT")

# shared field kinds: one definition each
MODEL = Str(128, min_len=1, pattern=NAME_PATTERN)
MODEL_OR_DEFAULT = Str(128, pattern=NAME_PATTERN)  # "" = the server's default model
SERVICE = Str(128, min_len=1, pattern=NAME_PATTERN)
ID = Str(128)  # request/command/trajectory ids: opaque, echoed back
CODE = Str(64, min_len=1, pattern=r"[a-z][a-z0-9_]*")
TEXT = Str(4096)
LABEL = Str(64, min_len=1)  # pose names, flags, contact names
STAMP_S = Float(0.0)
SEQ = Int(0, 2**64 - 1)
DURATION_S = Float(0.0, 3600.0, lo_open=True)
JOINTS = Floats((N_JOINTS,))
US = Float(0.0)

# Defaults that the services and the library take from here, the lowest layer that states them
MAX_LATENTS = 10000  # latents in one trajectory request (the model server may allow fewer)
WAYPOINTS_RANGE = (2, 4096)  # fork-tip waypoints of one trajectory
N_WAYPOINTS = 64  # what a trajectory request without n_waypoints gets, and the planner asks for
DURATION_S_DEFAULT = 6.4  # the same, for the duration of a decoded motion (s)
# a latent search's tolerances (degrees) and box |z_i| <= bound, when the request gives none
SEARCH_TILT_TOL_DEG, SEARCH_AZIMUTH_TOL_DEG, SEARCH_LEVEL_TOL_DEG, SEARCH_BOUND = 1.0, 5.0, 2.0, 3.0
# a snapshot's size (px): the least a request may ask for, the size it gets by default, the most (width, height)
SNAPSHOT_MIN_PX, SNAPSHOT_DEFAULT_PX, SNAPSHOT_MAX_PX = 16, (320, 240), (1920, 1080)
FOOD_JITTER_MAX_M = 0.05  # the farthest a place request may ask the slice to land from the mark
# the model a request that names none ("") is decoded with, unless the planner's or the model server's
# settings name another: the shipped CurvVAE
DEFAULT_MODEL = "curvvae"


@message
class TrajectoryRequest(Message):
    """client -> model server (``model/<model>/trajectory``): decode K latents into trajectories."""

    DIMS: ClassVar = {"K": (1, MAX_LATENTS), "L": (1, 64)}
    latents: np.ndarray = wire(Floats(("K", "L"), wire="bin"))  # (K, L)
    model: str = wire(MODEL_OR_DEFAULT, "")
    n_waypoints: int = wire(Int(*WAYPOINTS_RANGE), N_WAYPOINTS)
    duration_s: float = wire(DURATION_S, DURATION_S_DEFAULT)
    request_id: str = wire(ID, "")


@message
class TrajectoryReply(Message):
    """model server -> client: K trajectories of n timed poses with D named coordinates."""

    DIMS: ClassVar = {"K": (1, MAX_LATENTS), "n": WAYPOINTS_RANGE, "D": (1, 64)}
    model: str = wire(MODEL)
    t_s: np.ndarray = wire(Floats(("n",), wire="bin", lo=0.0, increasing=True))  # (n,)
    poses: np.ndarray = wire(Floats(("K", "n", "D"), wire="bin"))  # (K, n, D), units per pose_names
    pose_names: tuple[str, ...] = wire(ListOf(LABEL, length="D", as_tuple=True))
    flags: list[list[str]] = wire(ListOf(ListOf(LABEL, max_items=64), length="K", max_items=MAX_LATENTS))  # per trajectory (K as many as latents)
    latent_mahalanobis: np.ndarray = wire(Floats(("K",), wire="bin", lo=0.0))  # (K,), to the model's latent stats
    request_id: str = wire(ID, "")


# TrajectoryReply.flags: what the model server says of a latent (to its model's LATENT_STATS_SOURCES)
FLAG_OUTSIDE_DISTRIBUTION = "latent_outside_training_distribution"
FLAG_OUTSIDE_PRIOR = "latent_outside_prior_distribution"  # the same check, for models with prior latent_stats
FLAG_OUTSIDE_RANGE = "latent_outside_training_range"
OUT_OF_DISTRIBUTION_FLAGS = (FLAG_OUTSIDE_DISTRIBUTION, FLAG_OUTSIDE_PRIOR)  # what a planner refuses


@message
class ModelInfo(Message):
    """model server -> client (``model/<model>/info``): the artifact's metadata as JSON."""

    model: str = wire(MODEL)
    info: dict[str, Any] = wire(Json())


# what a model's latent statistics (and so its out-of-distribution flags) measure to: its own training
# latents, or the VAE prior N(0, I) where those are not published (curvvae.artifact's latent_stats "source")
LATENT_STATS_SOURCES = ("training", "prior")

_MODEL_ENTRY = Record({
    "name": MODEL, "family": LABEL, "setting": LABEL,
    "latent_dim": Int(1, 64), "data_dim": Int(1, 1 << 20), "default": Bool(),
    "source": Str(256, min_len=1),  # one line: where the model comes from ("trained on ...", "imported from ...")
    "latent_stats": Str(choices=LATENT_STATS_SOURCES),
})


@message
class ModelList(Message):
    """model server -> client (``model/list``): the models it serves, at most one default."""

    SCHEMA_VERSION: ClassVar[int] = 2  # 2: each entry says its source and latent_stats
    SUPPORTED_VERSIONS: ClassVar[tuple[int, ...]] = (2,)
    models: list[dict[str, Any]] = wire(ListOf(_MODEL_ENTRY, max_items=1024))

    def _check_message(self) -> None:
        names = [m["name"] for m in self.models]
        for i, name in enumerate(names):
            if name in names[:i]:
                self._fail("models", f"duplicate model name {name!r}", f"[{i}]['name']")
        defaults = [i for i, m in enumerate(self.models) if m["default"]]
        if len(defaults) > 1:
            self._fail("models", f"expected at most one default model, got {len(defaults)}",
                       f"[{defaults[1]}]['default']")


@message
class LatentSearchRequest(Message):
    """client -> model server (``model/<model>/latent_search``): latents whose decoded start pose puts the
    prongs ``tilt_deg`` off vertical, approaching from the reference latent's direction with the prongs level
    (curvvae.latent_search). ``reference_latent`` empty: the training latents' mean."""

    DIMS: ClassVar = {"K": (1, 16), "R": (0, 64)}
    tilt_deg: np.ndarray = wire(Floats(("K",), lo=0.0, hi=180.0))  # (K,) targets, degrees off vertical
    model: str = wire(MODEL_OR_DEFAULT, "")
    tilt_tol_deg: float = wire(Float(0.0, 10.0, lo_open=True), SEARCH_TILT_TOL_DEG)
    azimuth_tol_deg: float = wire(Float(0.0, 180.0, lo_open=True), SEARCH_AZIMUTH_TOL_DEG)
    level_tol_deg: float = wire(Float(0.0, 90.0, lo_open=True), SEARCH_LEVEL_TOL_DEG)
    latent_bound: float = wire(Float(0.0, 100.0, lo_open=True), SEARCH_BOUND)  # search |z_i| <= latent_bound
    reference_latent: np.ndarray = wire(Floats(("R",)), ())  # (R,): R = 0 or the model's latent size
    request_id: str = wire(ID, "")


@message
class LatentSearchReply(Message):
    """model server -> client: per target the latent found (the closest miss where ``reached`` is false,
    ``notes`` saying why) and what its start pose achieves."""

    DIMS: ClassVar = {"K": (1, 16), "L": (1, 64)}
    model: str = wire(MODEL)
    target_tilt_deg: np.ndarray = wire(Floats(("K",), lo=0.0, hi=180.0))  # (K,)
    reached: list[bool] = wire(ListOf(Bool(), length="K"))
    latents: np.ndarray = wire(Floats(("K", "L"), wire="bin"))  # (K, L)
    tilt_deg: np.ndarray = wire(Floats(("K",), lo=0.0, hi=180.0))  # (K,) achieved
    azimuth_error_deg: np.ndarray = wire(Floats(("K",), lo=-180.0, hi=180.0))  # (K,) vs the reference
    prong_line_deg: np.ndarray = wire(Floats(("K",), lo=-90.0, hi=90.0))  # (K,) 0 = prongs level
    latent_mahalanobis: np.ndarray = wire(Floats(("K",), lo=0.0))  # (K,) distance to the training latents
    notes: list[str] = wire(ListOf(TEXT, length="K"))  # why a target was missed; "" where reached
    reference_azimuth_deg: float = wire(Float(-180.0, 180.0))
    prong_axis_fork: np.ndarray = wire(Floats((3,), unit_norm_tol=1e-6))  # the prong line, fork frame
    request_id: str = wire(ID, "")

    def _check_message(self) -> None:
        for i, (ok, note) in enumerate(zip(self.reached, self.notes)):
            if ok == bool(note):
                self._fail("notes", "expected a note exactly where a target was not reached, got "
                                    f"{note!r} for reached={ok}", f"[{i}]")


@message
class ErrorReply(Message):
    """Any queryable -> client, instead of the reply: ``code`` is machine-readable (ERROR_CODES)."""

    code: str = wire(CODE)
    message: str = wire(TEXT)
    request_id: str = wire(ID, "")


@message
class Event(Message):
    """A human-readable accept/reject/fault event on ``events/<service>``."""

    STREAM: ClassVar = True
    service: str = wire(SERVICE)
    code: str = wire(CODE)
    level: str = wire(Str(choices=EVENT_LEVELS))
    message: str = wire(TEXT)
    stamp_s: float = wire(STAMP_S)
    seq: int = wire(SEQ)
    details: dict[str, Any] = wire(Json(), default_factory=dict)


@message
class LatentCommand(Message):
    """user -> planner on ``fork/latent`` (msgpack form; latent.py parses the text forms)."""

    SCHEMA_VERSION: ClassVar[int] = 2  # 2: `fastest`; a version 1 message reads as fastest = false
    SUPPORTED_VERSIONS: ClassVar[tuple[int, ...]] = (1, 2)
    DIMS: ClassVar = {"L": (1, 64)}
    latent: np.ndarray = wire(Floats(("L",)))  # (L,)
    model: str = wire(MODEL_OR_DEFAULT, "")
    duration_s: float | None = wire(Float(0.0, 3600.0, lo_open=True, optional=True), None)  # None: planner default
    command_id: str = wire(ID, "")
    fastest: bool = wire(Bool(), False)  # the learned motion as fast as the joint limits allow

    def _check_message(self) -> None:
        if self.fastest and self.duration_s is not None:
            self._fail("fastest", f"asks for the fastest motion and duration_s = {self.duration_s:g} s: give one")


@message
class JointTrajectory(Message):
    """planner -> controller: N timed joint waypoints; times count from reception."""

    STREAM: ClassVar = True
    DIMS: ClassVar = {"N": (1, 100_000)}
    trajectory_id: str = wire(ID)
    q_rad: np.ndarray = wire(Floats(("N", N_JOINTS), wire="bin"))  # (N, 7)
    time_to_goal_s: np.ndarray = wire(Floats(("N",), wire="bin", lo=0.0, lo_open=True, increasing=True))  # (N,)
    stamp_s: float = wire(STAMP_S)
    seq: int = wire(SEQ)


@message
class ControllerState(Message):
    """controller status (~50 Hz): the command it actually applied and why it is in its mode."""

    STREAM: ClassVar = True
    mode: str = wire(Str(choices=CONTROLLER_MODES))
    reason: str = wire(TEXT)
    trajectory_id: str = wire(ID)
    progress: float = wire(Float(0.0, 1.0))
    tracking_error_rad: np.ndarray = wire(JOINTS)  # (7,) q_cmd - q
    q_cmd_rad: np.ndarray = wire(JOINTS)  # (7,)
    tau_cmd_nm: np.ndarray = wire(JOINTS)  # (7,)
    loop_period_us_p50: float = wire(US)
    loop_period_us_p99: float = wire(US)
    loop_period_us_max: float = wire(US)
    overruns: int = wire(SEQ)
    stamp_s: float = wire(STAMP_S)
    seq: int = wire(SEQ)


@message
class RobotEffort(Message):
    """controller -> robot (500 Hz): joint torques to apply."""

    STREAM: ClassVar = True
    tau_nm: np.ndarray = wire(JOINTS)  # (7,)
    stamp_s: float = wire(STAMP_S)
    seq: int = wire(SEQ)


@message
class RobotState(Message):
    """robot -> controller (500 Hz): measured joint state and tool tip pose in the base frame."""

    STREAM: ClassVar = True
    q_rad: np.ndarray = wire(JOINTS)  # (7,)
    dq_rad_s: np.ndarray = wire(JOINTS)  # (7,)
    tau_nm: np.ndarray = wire(JOINTS)  # (7,) measured
    tip_position_m: np.ndarray = wire(Floats((3,)))  # (3,) base frame
    tip_quat_wxyz: np.ndarray = wire(Floats((4,), unit_norm_tol=1e-6))  # (4,) base frame, unit
    contacts: list[str] = wire(ListOf(LABEL, max_items=64))  # link names in contact
    stamp_s: float = wire(STAMP_S)
    seq: int = wire(SEQ)


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SNAPSHOT_MAX_BYTES = 16 << 20


@message
class SnapshotRequest(Message):
    """client -> sim robot (``robot/snapshot``): the image size wanted. A query without payload takes the
    sim's configured size."""

    width_px: int = wire(Int(SNAPSHOT_MIN_PX, SNAPSHOT_MAX_PX[0]), SNAPSHOT_DEFAULT_PX[0])
    height_px: int = wire(Int(SNAPSHOT_MIN_PX, SNAPSHOT_MAX_PX[1]), SNAPSHOT_DEFAULT_PX[1])


@message
class Snapshot(Message):
    """sim robot -> client (``robot/snapshot``): a PNG of the scene, rendered headless."""

    png: bytes = wire(Bytes(SNAPSHOT_MAX_BYTES, min_len=33))  # signature + IHDR at least
    width_px: int = wire(Int(1, SNAPSHOT_MAX_PX[0]))
    height_px: int = wire(Int(1, SNAPSHOT_MAX_PX[1]))
    stamp_s: float = wire(STAMP_S)  # the sim's state clock (see RobotState from that sim)
    state_seq: int = wire(SEQ)  # seq of the last RobotState published before the image was taken

    def _check_message(self) -> None:
        # PNG: 8-byte signature, then the IHDR chunk (length 13, type, width, height as big-endian u32)
        if self.png[:8] != PNG_SIGNATURE or self.png[12:16] != b"IHDR":
            self._fail("png", f"expected a PNG (signature and IHDR chunk), got {self.png[:16]!r}")
        width, height = struct.unpack(">II", self.png[16:24])
        if (width, height) != (self.width_px, self.height_px):
            self._fail("png", f"image is {width}x{height} px, width_px x height_px say "
                              f"{self.width_px}x{self.height_px}")



@message
class PlanReply(Message):
    """planner -> client (``curvvae/planner/plan``, the dry run): the joint trajectory it would send, and why
    it is safe. Waypoints 0 .. n_approach-1 bring the fork from the arm's pose down onto the learned
    trajectory's start; the rest are the learned trajectory's waypoints."""

    DIMS: ClassVar = {"N": (1, 100_000)}
    model: str = wire(MODEL)
    q_rad: np.ndarray = wire(Floats(("N", N_JOINTS), wire="bin"))  # (N, 7) joint waypoints
    time_to_goal_s: np.ndarray = wire(Floats(("N",), wire="bin", lo=0.0, lo_open=True, increasing=True))  # (N,)
    tip_position_m: np.ndarray = wire(Floats(("N", 3), wire="bin"))  # (N, 3) fork-tip targets, base frame
    position_error_m: np.ndarray = wire(Floats(("N",), wire="bin", lo=0.0))  # (N,) IK residual per waypoint
    rotation_error_rad: np.ndarray = wire(Floats(("N",), wire="bin", lo=0.0))  # (N,)
    n_approach: int = wire(Int(0, 100_000))
    duration_s: float = wire(Float(0.0, lo_open=True))
    peak_joint_speed_rad_s: float = wire(Float(0.0))
    min_limit_margin_rad: float = wire(Float(0.0))
    flags: list[str] = wire(ListOf(LABEL, max_items=64))  # the model server's flags for the latent
    report: dict[str, Any] = wire(Json())  # the rest of the report (timings, which joint, ...), JSON values
    command_id: str = wire(ID, "")  # echoed from the LatentCommand

    def _check_message(self) -> None:
        if self.n_approach >= len(self.q_rad):
            self._fail("n_approach", f"expected fewer than the {len(self.q_rad)} waypoints, got {self.n_approach}")


# the verdict of a feasibility map's cell that the planner would execute; the others are its refusal codes
FEASIBILITY_PLANNED = "planned"
FEASIBILITY_MAX_N = 81  # grid points per axis


@message
class FeasibilityRequest(Message):
    """client -> planner (``planner/feasibility``): the planner's verdict over a 2-D slice of the latent box.

    The slice runs over latent coordinates ``axes`` (x, then y) from ``lo`` to ``hi`` in ``n`` points each;
    every other coordinate is held at ``latent``'s value (``latent`` is the current latent: its entries on
    the two axes do not change the slice). Each cell is judged as a dry run of that latent from the arm's
    current pose would judge it, with the same ``duration_s`` / ``fastest`` as a LatentCommand. Nothing moves.
    """

    DIMS: ClassVar = {"L": (2, 64)}
    latent: np.ndarray = wire(Floats(("L",)))  # (L,) the current latent
    axes: list[int] = wire(ListOf(Int(0, 63), length=2))  # latent indices of the slice's x and y
    lo: np.ndarray = wire(Floats((2,), lo=-100.0, hi=100.0))  # (2,) x and y from ...
    hi: np.ndarray = wire(Floats((2,), lo=-100.0, hi=100.0))  # (2,) ... to
    n: int = wire(Int(2, FEASIBILITY_MAX_N), 41)  # grid points per axis
    model: str = wire(MODEL_OR_DEFAULT, "")  # "" = the planner's default model
    duration_s: float | None = wire(Float(0.0, 3600.0, lo_open=True, optional=True), None)  # as in LatentCommand
    fastest: bool = wire(Bool(), False)  # as in LatentCommand
    request_id: str = wire(ID, "")

    def _check_message(self) -> None:
        x, y = self.axes
        if x == y:
            self._fail("axes", f"expected two different latent indices, got {x} twice")
        for i, a in enumerate(self.axes):
            if a >= len(self.latent):
                self._fail("axes", f"index {a} is outside the latent's {len(self.latent)} coordinates", f"[{i}]")
        for i in range(2):
            if not self.lo[i] < self.hi[i]:
                self._fail("hi", f"expected hi > lo on the {'xy'[i]} axis, got lo = {self.lo[i]:g}, "
                                 f"hi = {self.hi[i]:g}", f"[{i}]")
        if self.fastest and self.duration_s is not None:
            self._fail("fastest", f"asks for the fastest motion and duration_s = {self.duration_s:g} s: give one")


@message
class FeasibilityReply(Message):
    """planner -> client: per cell of the slice the planner's verdict, the learned motion's start tilt and
    the planned duration. Cell [iy][ix] is the latent with coordinate ``axes[0]`` = ``x[ix]`` and
    ``axes[1]`` = ``y[iy]`` (row-major, y outer), the others as in ``latent``."""

    DIMS: ClassVar = {"L": (2, 64), "G": (2, FEASIBILITY_MAX_N), "V": (1, 64)}
    model: str = wire(MODEL)
    latent: np.ndarray = wire(Floats(("L",)))  # (L,) the held coordinates, as requested
    axes: list[int] = wire(ListOf(Int(0, 63), length=2))
    n: int = wire(Int(2, FEASIBILITY_MAX_N))
    x: np.ndarray = wire(Floats(("G",), wire="bin", increasing=True))  # (n,) values of latent[axes[0]]
    y: np.ndarray = wire(Floats(("G",), wire="bin", increasing=True))  # (n,) values of latent[axes[1]]
    verdict_codes: list[str] = wire(ListOf(CODE, length="V", max_items=64))  # "planned", then refusal codes
    verdict: list[list[int]] = wire(ListOf(ListOf(Int(0, 63), length="G", max_items=FEASIBILITY_MAX_N),
                                           length="G", max_items=FEASIBILITY_MAX_N))  # [iy][ix] into verdict_codes
    tilt_deg: np.ndarray = wire(Floats(("G", "G"), wire="bin", lo=0.0, hi=180.0))  # (n, n) learned start tilt
    duration_s: np.ndarray = wire(Floats(("G", "G"), wire="bin", lo=0.0))  # (n, n) planned; 0 where refused
    latent_mahalanobis: np.ndarray = wire(Floats(("G", "G"), wire="bin", lo=0.0))  # (n, n) the model server's
    q_rad: np.ndarray = wire(JOINTS)  # (7,) the arm's joint angles the cells were planned from
    elapsed_s: float = wire(Float(0.0))  # the planner's time for this reply (a cached one: the look-up)
    cached: bool = wire(Bool())  # served from the planner's cache
    request_id: str = wire(ID, "")

    def _check_message(self) -> None:
        if len(self.x) != self.n:
            self._fail("n", f"expected the {len(self.x)} grid points of x and y, got {self.n}")
        x, y = self.axes
        if x == y or max(x, y) >= len(self.latent):
            self._fail("axes", f"expected two different indices below {len(self.latent)}, got {[x, y]}")
        if self.verdict_codes[0] != FEASIBILITY_PLANNED:
            self._fail("verdict_codes", f"expected {FEASIBILITY_PLANNED!r} first, got {self.verdict_codes[0]!r}", "[0]")
        for i, code in enumerate(self.verdict_codes):
            if code in self.verdict_codes[:i]:
                self._fail("verdict_codes", f"duplicate code {code!r}", f"[{i}]")
        v = np.asarray(self.verdict)
        if int(v.max()) >= len(self.verdict_codes):
            iy, ix = np.unravel_index(int(np.argmax(v)), v.shape)
            self._fail("verdict", f"index {int(v[iy, ix])} is beyond the {len(self.verdict_codes)} verdict codes",
                       f"[{iy}][{ix}]")
        wrong = (v == 0) != (self.duration_s > 0.0)
        if wrong.any():
            iy, ix = np.argwhere(wrong)[0]
            self._fail("duration_s", f"expected a duration > 0 exactly where the verdict is "
                                     f"{FEASIBILITY_PLANNED!r}, got {self.duration_s[iy, ix]:g} s for "
                                     f"{self.verdict_codes[v[iy, ix]]!r}", f"[{iy}][{ix}]")


@message
class HoldCommand(Message):
    """operator -> controller (``controller/hold``): stop where the arm is (HOLD at the measured pose, the
    motion abandoned); a controller in FAULT stays there."""

    reason: str = wire(Str(200, min_len=1))  # said in the controller's state and its event
    command_id: str = wire(ID, "")
    stamp_s: float = wire(STAMP_S, 0.0)  # the sender's monotonic clock


@message
class BaselineCommand(Message):
    """user -> planner on ``fork/baseline``: execute a hard-coded baseline (curvvae.baselines) by preset name,
    optionally with some of its parameters replaced (None: the preset's). Angles are off vertical, as the
    learned strategies' tilts; the ranges are curvvae.baselines.LIMITS. baseline.py parses the text forms."""

    baseline: str = wire(MODEL)  # preset name, e.g. "baseline-75"; the planner knows which exist
    prong_deg: float | None = wire(Float(0.0, 89.0, optional=True), None)  # the tines off vertical
    line_deg: float | None = wire(Float(0.0, 80.0, optional=True), None)  # the skewering line off vertical
    azimuth_deg: float | None = wire(Float(-180.0, 180.0, optional=True), None)  # heading, demonstrations' frame
    insertion_depth_m: float | None = wire(Float(0.001, 0.2, optional=True), None)  # the line starts this high
    lift_height_m: float | None = wire(Float(0.001, 0.5, optional=True), None)  # then straight up this far
    duration_s: float | None = wire(Float(0.0, 3600.0, lo_open=True, optional=True), None)  # None: the preset's
    command_id: str = wire(ID, "")
    fastest: bool = wire(Bool(), False)  # as fast as the joint limits allow

    def _check_message(self) -> None:
        if self.fastest and self.duration_s is not None:
            self._fail("fastest", f"asks for the fastest motion and duration_s = {self.duration_s:g} s: give one")


# the sim's plate presets (its settings give each a friction coefficient); "custom": a place request's own
PLATE_PRESETS = ("paper", "ceramic")
PLATE_CUSTOM = "custom"


@message
class FoodPlaceRequest(Message):
    """client -> sim robot (``robot/food/place``): a fresh banana slice, at rest on the plate at the marked
    location moved by a seeded offset drawn uniformly from the disc of radius ``jitter_m``; the plate's
    friction from ``plate`` (a preset) or ``friction`` (a coefficient), not both. A slice on the fork is taken
    off it. Nothing else moves. Reply: FoodState (or ErrorReply)."""

    plate: str = wire(Str(choices=("",) + PLATE_PRESETS), "")  # "" = the sim's configured preset
    friction: float | None = wire(Float(0.0, 2.0, lo_open=True, optional=True), None)  # slice on plate
    jitter_m: float | None = wire(Float(0.0, FOOD_JITTER_MAX_M, optional=True), None)  # None: the sim's default
    seed: int = wire(Int(0, 2**32 - 1), 0)  # the same seed, the same offset
    request_id: str = wire(ID, "")

    def _check_message(self) -> None:
        if self.plate and self.friction is not None:
            self._fail("friction", f"a plate preset ({self.plate!r}) and a friction ({self.friction:g}) are "
                                   "given: give one")


@message
class FoodState(Message):
    """sim robot -> client (``robot/food/state``; also the reply to ``robot/food/place``): the banana slice now.

    Positions are of the slice's centre, base frame. ``load_n`` / ``hold_n``: while skewered, the load along
    the tines (weight and the fork's acceleration) and what friction along the inserted tines can hold; before
    a puncture, the tines' push along their axis and the force that would puncture (per tine in contact)."""

    stamp_s: float = wire(STAMP_S)  # the sim's state clock (that of its RobotState.stamp_s) when read
    sim_time_s: float = wire(Float(0.0))  # the sim's physics time when read
    position_m: np.ndarray = wire(Floats((3,)))  # (3,) slice centre
    quat_wxyz: np.ndarray = wire(Floats((4,), unit_norm_tol=1e-6))  # (4,) unit; the slice's axis is its +z
    skewered: bool = wire(Bool())
    depth_m: float = wire(Float(0.0))  # the deepest tine's inserted length; 0 unless skewered
    tines_in: int = wire(Int(0, 16))  # tines in the slice (skewered) or touching it (before a puncture)
    load_n: float = wire(Float(0.0))
    hold_n: float = wire(Float(0.0))
    on_plate: bool = wire(Bool())  # resting on (touching) the plate's top
    plate: str = wire(Str(choices=PLATE_PRESETS + (PLATE_CUSTOM,)))
    friction: float = wire(Float(0.0, 2.0, lo_open=True))  # slice on plate, the coefficient in use
    marked_m: np.ndarray = wire(Floats((3,)))  # (3,) where a slice placed without jitter sits
    placed_m: np.ndarray = wire(Floats((3,)))  # (3,) where this slice was placed
    displacement_m: np.ndarray = wire(Floats((3,)))  # (3,) position_m - placed_m
    placement: int = wire(SEQ)  # placements since the sim started (0: the slice placed at start-up)
    punctured_at_s: float | None = wire(Float(0.0, optional=True), None)  # sim time of its last puncture
    released_at_s: float | None = wire(Float(0.0, optional=True), None)  # sim time it last came off the tines
    request_id: str = wire(ID, "")  # the request_id of the FoodPlaceRequest that placed this slice


# the acquisition trials' operator questions (services/trials): the step and the answers each allows
TRIAL_STEPS = ("place", "judge")
TRIAL_ANSWERS = {"place": ("placed", "stop"), "judge": ("success", "missed", "slid", "fell")}
TRIAL_ANSWER_SOURCES = ("console", "terminal")
_TRIAL_ANSWER = Str(16, choices=tuple(dict.fromkeys(a for v in TRIAL_ANSWERS.values() for a in v)))


@message
class TrialPrompt(Message):
    """trials runner -> operator consoles (``trials/prompt``): the question a person must answer now, or
    (``open`` false) that none is asked any more; re-published while open, so a console opened later sees it."""

    open: bool = wire(Bool())
    trial_id: str = wire(ID, "")
    attempt: int = wire(Int(0, 1 << 20), 0)
    step: str = wire(Str(choices=("",) + TRIAL_STEPS), "")  # "" only when closed
    strategy: str = wire(Str(128), "")
    plate: str = wire(Str(64), "")
    position: str = wire(Str(32), "")  # "3/42": the trial's place in the plan
    question: str = wire(TEXT, "")
    answers: tuple[str, ...] = wire(ListOf(_TRIAL_ANSWER, max_items=8, as_tuple=True), ())  # the step's TRIAL_ANSWERS
    stamp_s: float = wire(STAMP_S, 0.0)
    seq: int = wire(SEQ, 0)

    def _check_message(self) -> None:
        if not self.open:
            return
        if not self.trial_id or not self.step:
            self._fail("step", "an open prompt names its trial_id and step")
        bad = [a for a in self.answers if a not in TRIAL_ANSWERS[self.step]]
        if bad or not self.answers:
            self._fail("answers", f"the {self.step} step allows {', '.join(TRIAL_ANSWERS[self.step])}, got "
                                  f"{list(self.answers)}")


@message
class TrialAnswer(Message):
    """operator console (or the runner's terminal) -> trials runner (``trials/answer``): a person's answer to
    the prompt of that trial, attempt and step; the runner takes the first valid one and ignores the rest."""

    trial_id: str = wire(Str(128, min_len=1))
    attempt: int = wire(Int(0, 1 << 20))
    step: str = wire(Str(choices=TRIAL_STEPS))
    answer: str = wire(_TRIAL_ANSWER)
    who: str = wire(Str(choices=TRIAL_ANSWER_SOURCES))
    stamp_s: float = wire(STAMP_S, 0.0)

    def _check_message(self) -> None:
        if self.answer not in TRIAL_ANSWERS[self.step]:
            self._fail("answer", f"the {self.step} step allows {', '.join(TRIAL_ANSWERS[self.step])}, got "
                                 f"{self.answer!r}")


MESSAGES: dict[str, type[Message]] = {cls.__name__: cls for cls in (
    TrajectoryRequest, TrajectoryReply, ModelInfo, ModelList, ErrorReply, Event, LatentCommand,
    JointTrajectory, ControllerState, RobotEffort, RobotState, SnapshotRequest, Snapshot, PlanReply,
    LatentSearchRequest, LatentSearchReply, FeasibilityRequest, FeasibilityReply, HoldCommand, BaselineCommand,
    FoodPlaceRequest, FoodState, TrialPrompt, TrialAnswer,
)}
