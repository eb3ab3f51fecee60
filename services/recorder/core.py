"""The recorder without Zenoh: which message goes into which MCAP file, and the files' life.

Every sample the adapter hands over (key, payload, encoding, receive times) is decoded with its message
class and written, as its JSON meaning, to the open *execution file* or else to the *rolling file*:

- an execution file opens at a command (``fork/latent`` or ``fork/baseline``) and holds everything from
  there: the planner's event for that command (its report), the controller trajectory it became, the
  500 Hz robot state and effort, the controller's status, every service's events, and the link frames and
  fork-tip paths for the 3D view. It closes ``hold_s`` after the motion ended (the controller holding at
  the end, stopped, or in FAULT), or at once where the planner refused the command, or ``plan_timeout_s``
  after a command no trajectory came of. Before it closes, `finish` adds what the adapter asked for
  once the hold ended: the model's identity and reply, the planner's plan with its report;
- a command that arrives while an execution is open goes into that file; where the planner takes it
  (a preempting planner), the open execution closes and the new one opens with it;
- the rolling file holds the rest; a new one starts every ``rolling_s``.

The disk budget covers every ``.mcap`` in the folder: past it, the oldest closed files are deleted and an
event names them. Sequence numbers of every stream are checked as they arrive; gaps are counted.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime
import json
import logging
import os
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from curvvae_proto.baseline import parse_fork_command
from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import BaselineCommand, ControllerState, Event, JointTrajectory
from mcap.writer import CompressionType, Writer
from services.trials.judge import HOLD_S

from .figures import planned_tips, tip_figures
from .scene import ArmScene
from .schemas import DERIVED_CHANNELS, QUERIED_CHANNELS, Channel, channel_for_key

__all__ = ["RecorderConfig", "Recorder", "Execution", "RecorderError", "PROFILE", "EXECUTION_METADATA"]

log = logging.getLogger("curvvae.recorder")

PROFILE = "curvvae"  # the MCAP header's profile
EXECUTION_METADATA = "execution"  # the metadata record an execution file ends with
STREAMS_METADATA = "streams"  # per channel: messages, first and last seq, seq gaps
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")
_JSON = msgspec.json.Encoder()


class RecorderError(RuntimeError):
    """The recorder cannot record (its folder cannot be written); says which folder and why."""


@dataclasses.dataclass(frozen=True)
class RecorderConfig:
    directory: Path
    disk_budget_bytes: int = 2_000_000_000
    exclude: tuple[str, ...] = ()  # topics left out, e.g. "/robot/effort"
    compression: str = "zstd"
    chunk_bytes: int = 256 << 10  # what a kill -9 can lose at most, per file
    hold_s: float = HOLD_S  # recorded after the motion ends: the hold a trial is judged over
    plan_timeout_s: float = 10.0  # a command that becomes no trajectory in this long ends its file
    max_execution_s: float = 600.0
    rolling_s: float = 300.0
    frames_hz: float = 25.0  # link frames for the 3D view, from the robot state
    tip_path_hz: float = 50.0  # executed fork-tip path samples
    tip_path_publish_hz: float = 2.0  # how often the executed path's line is re-sent while it grows


class _File:
    """One open MCAP file: its channels registered on first use; sizes and seq checks per channel."""

    def __init__(self, path: Path, config: RecorderConfig, metadata: dict[str, str], urdf: str) -> None:
        self.path = path
        self._raw = open(path, "xb")  # flushed by every tick: a completed chunk reaches the disk within 0.1 s
        self.writer = Writer(self._raw, chunk_size=config.chunk_bytes, compression=COMPRESSION[config.compression])
        self.writer.start(profile=PROFILE, library="curvvae-recorder")
        self.writer.add_metadata("recording", metadata)
        now = time.time_ns()
        self.writer.add_attachment(now, now, "gen3.urdf", "application/xml", urdf.encode())
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.seqs: dict[str, list[int]] = {}  # topic -> [first, last, gaps]
        self.first_ns = self.last_ns = 0

    def write(self, ch: Channel, data: bytes, log_ns: int, publish_ns: int, seq: int | None = None) -> None:
        cid = self._channels.get(ch.topic)
        if cid is None:
            sid = self._schemas.get(ch.schema_name)
            if sid is None:
                sid = self._schemas[ch.schema_name] = self.writer.register_schema(ch.schema_name, ch.schema_encoding,
                                                                                   ch.schema)
            cid = self._channels[ch.topic] = self.writer.register_channel(ch.topic, ch.message_encoding, sid)
            self.counts[ch.topic] = 0
        n = self.counts[ch.topic]
        self.writer.add_message(cid, log_ns, data, publish_ns, sequence=(seq if seq is not None else n) & 0xFFFFFFFF)
        self.counts[ch.topic] = n + 1
        self.first_ns = self.first_ns or log_ns
        self.last_ns = log_ns
        if seq is not None:
            s = self.seqs.get(ch.topic)
            if s is None:
                self.seqs[ch.topic] = [seq, seq, 0]
            else:
                if seq > s[1] + 1:
                    s[2] += seq - s[1] - 1
                s[1] = seq

    def size(self) -> int:
        return self._raw.tell()

    def flush(self) -> None:
        self._raw.flush()

    def close(self, metadata: dict[str, dict[str, str]]) -> None:
        try:
            streams = {t: json.dumps({"messages": self.counts[t], **({"first_seq": s[0], "last_seq": s[1], "seq_gaps": s[2]}
                                                                      if (s := self.seqs.get(t)) else {})})
                       for t in self.counts}
            self.writer.add_metadata(STREAMS_METADATA, streams)
            for name, data in metadata.items():
                self.writer.add_metadata(name, data)
            self.writer.finish()
        finally:
            self._raw.close()


@dataclasses.dataclass
class Execution:
    """An execution file's subject: the command and what became of it."""

    file: _File
    kind: str  # "latent" or "baseline"
    command: dict[str, Any]  # the parsed command's JSON meaning
    command_id: str
    opened_mono_s: float
    opened_wall: str
    trajectory_id: str = ""
    report: dict[str, Any] = dataclasses.field(default_factory=dict)  # the planner's trajectory_sent details
    started_mono_s: float | None = None
    ended_mono_s: float | None = None  # the motion's end (or the refusal)
    outcome: str = ""  # done, stopped, fault, refused, no_trajectory, preempted, too_long, recorder_stopped
    reason: str = ""
    tracking_sq: float = 0.0
    tracking_max_rad: float = 0.0
    tracking_n: int = 0
    extra: dict[str, str] = dataclasses.field(default_factory=dict)
    tip_path: list = dataclasses.field(default_factory=list)
    planned_tip: Any = None  # (positions (N, 3), quaternions (N, 4)) of the trajectory's waypoints
    trajectory: JointTrajectory | None = None
    trajectory_wall_ns: int = 0
    states: list = dataclasses.field(default_factory=list)  # (receive wall ns, tip position, tip quaternion)
    pending: dict = dataclasses.field(default_factory=dict)  # trajectories seen before the planner's event
    payload: tuple[bytes, str] | None = None  # the command's bytes and Zenoh encoding, as they came

    def summary(self) -> dict[str, str]:
        """The execution metadata record (what `curvvae recordings list` shows): strings, as MCAP's are."""
        rms = (self.tracking_sq / self.tracking_n) ** 0.5 if self.tracking_n else float("nan")
        out = {"kind": self.kind, "command_id": self.command_id, "command": json.dumps(self.command),
               "opened_utc": self.opened_wall, "trajectory_id": self.trajectory_id, "outcome": self.outcome,
               "reason": self.reason, "tracking_rms_rad": repr(rms), "tracking_max_rad": repr(self.tracking_max_rad),
               "report": json.dumps(self.report),
               "motion_s": repr(self.ended_mono_s - self.started_mono_s)
               if self.started_mono_s is not None and self.ended_mono_s is not None else ""}
        out["figures"] = json.dumps(self.figures())
        out.update(self.extra)
        return out

    def figures(self) -> dict[str, float]:
        """The demo's tracking figures of this execution (figures.tip_figures), {} before a motion."""
        if self.trajectory is None or not self.states or self.planned_tip is None:
            return {}
        t = np.array([s[0] for s in self.states]) * 1e-9
        return tip_figures(self.trajectory_wall_ns * 1e-9, self.trajectory.time_to_goal_s,
                           int(self.report.get("n_approach", 0)), self.planned_tip[0], self.planned_tip[1], t,
                           np.array([s[1] for s in self.states]), np.array([s[2] for s in self.states]))


def _fast_classes() -> dict[type, frozenset[str]]:
    """The messages whose msgpack map, decoded as it is, is their JSON meaning (no typed binary arrays), checked
    on every example of the contract: these are read with msgspec alone, the rest through the codec."""
    from curvvae_proto.examples import message_examples

    plain = msgspec.msgpack.Decoder()
    by_class: dict[type, bool] = {}
    for ex in message_examples().values():
        raw = plain.decode(ex.encode())
        raw.pop("schema_version", None)
        by_class[type(ex)] = by_class.get(type(ex), True) and raw == ex.to_dict()
    return {c: frozenset(f.name for f in dataclasses.fields(c)) for c, ok in by_class.items() if ok}


_PLAIN = msgspec.msgpack.Decoder(dict)
_FAST: dict[type, frozenset[str]] | None = None


def meaning(cls: type, payload: bytes) -> dict[str, Any]:
    """A payload's JSON meaning (``cls.decode(payload).to_dict()``). The 500 Hz streams' maps are their meaning
    already: for those, a map with exactly the message's fields and a version it reads is taken as it is
    (the receiver validates it; the recorder keeps what was sent), anything else goes through the codec."""
    global _FAST
    if _FAST is None:
        _FAST = _fast_classes()
    names = _FAST.get(cls)
    if names is not None:
        try:
            d = _PLAIN.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError):
            d = None
        if d is not None and d.pop("schema_version", None) in cls.SUPPORTED_VERSIONS and d.keys() == names:
            return d
    return cls.decode(payload).to_dict()


def _utc_name(wall_ns: int) -> str:
    return datetime.datetime.fromtimestamp(wall_ns / 1e9, datetime.timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")[:-4] + "Z"


class Recorder:
    """Feed it with `handle`, call `tick` a few times a second, `close` at the end. Not thread-safe: one
    thread drives it (the adapter's writer)."""

    def __init__(self, config: RecorderConfig, *, event: Callable[[str, str, str, dict], None] | None = None,
                 on_hold_end: Callable[[Execution], None] | None = None, live: Any = None,
                 wall_ns: Callable[[], int] = time.time_ns, mono_s: Callable[[], float] = time.monotonic,
                 scene: ArmScene | None = None) -> None:
        self.config = config
        self._event = event or (lambda level, code, message, details: None)
        self._on_hold_end = on_hold_end
        self._live = live
        self._wall_ns, self._mono_s = wall_ns, mono_s
        self.scene = scene or ArmScene()
        from curvvae.robot.kinematics import Kinematics

        self._kin = Kinematics()  # loaded now, not in the first execution (Pinocchio takes a second)
        self.directory = Path(config.directory)
        self.execution: Execution | None = None
        self.finishing: list[Execution] = []  # hold over, the adapter's queries under way (then `finish`)
        self.rolling: _File | None = None
        self._rolling_since = 0.0
        self._last_frames = -1.0
        self._last_tip = -1.0
        self._last_tip_pub = -1.0
        self._last_state_q = None
        self.stats = {"messages": 0, "bytes": 0, "bad": 0, "seq_gaps": 0, "files": 0, "rotated": 0}
        self._seq_last: dict[str, int] = {}
        self._stream_mono_s = self._mono_s()
        self._budget_warned = False
        self._check_directory()
        self._open_rolling()
        self._budget_checked = self._mono_s()
        self.enforce_budget()

    # --- files -------------------------------------------------------------------------------------------

    def _check_directory(self) -> None:
        d = self.directory
        try:
            d.mkdir(parents=True, exist_ok=True)
            probe = d / f".write-test-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            raise RecorderError(f"recorder.directory {str(d)!r} is not writable: {e.strerror or e}: give a folder "
                                "this user may write (--directory), or fix its permissions") from None

    def _new_file(self, stem: str, metadata: dict[str, str]) -> _File:
        wall = self._wall_ns()
        name = f"{_utc_name(wall)}_{_SAFE.sub('_', stem)[:80]}.mcap"
        meta = {"started_utc": _utc_name(wall), "host": os.uname().nodename, **metadata}
        f = _File(self.directory / name, self.config, meta, self.scene.urdf)
        self.stats["files"] += 1
        self._write_static(f, wall)
        return f

    def _write_static(self, f: _File, wall: int) -> None:
        f.write(DERIVED_CHANNELS["robot_description"], _JSON.encode({"data": self.scene.urdf}), wall, wall)
        f.write(DERIVED_CHANNELS["scene"], self.scene.geometry(wall), wall, wall)
        if self._last_state_q is not None:
            f.write(DERIVED_CHANNELS["frames"], self.scene.transforms(self._last_state_q, wall), wall, wall)

    def _open_rolling(self) -> None:
        self.rolling = self._new_file("rolling", {"kind": "rolling"})
        self._rolling_since = self._mono_s()

    def _close_file(self, f: _File, metadata: dict[str, dict[str, str]]) -> None:
        try:
            f.close(metadata)
        except OSError as e:
            self._event("error", "recording_failed", f"could not finish {f.path.name}: {e}", {"file": str(f.path)})
        self.enforce_budget()

    def open_files(self) -> list[Path]:
        files = (self.rolling, self.execution.file if self.execution else None, *self._files(self.finishing))
        return [f.path for f in files if f is not None]

    @staticmethod
    def _files(executions: list[Execution]) -> list[_File]:
        return [ex.file for ex in executions]

    def enforce_budget(self) -> None:
        """Delete the oldest closed recordings while the folder holds more than the disk budget."""
        files = sorted(self.directory.glob("*.mcap"), key=lambda p: p.name)
        open_ = set(self.open_files())
        sizes = {}
        for p in files:
            try:
                sizes[p] = p.stat().st_size
            except OSError:
                pass
        total = sum(sizes.values())
        budget = self.config.disk_budget_bytes
        if total <= budget:
            self._budget_warned = False
            return
        removed, freed = [], 0
        for p in files:
            if total - freed <= budget:
                break
            if p in open_ or p not in sizes:
                continue
            try:
                p.unlink()
            except OSError as e:
                log.warning("could not remove %s: %s", p, e)
                continue
            removed.append(p.name)
            freed += sizes[p]
        if removed:
            self.stats["rotated"] += len(removed)
            self._event("warning", "recordings_rotated",
                        f"disk budget of {budget / 1e6:.1f} MB reached in {self.directory}: removed the {len(removed)} "
                        f"oldest recording(s) ({freed / 1e6:.1f} MB): {', '.join(removed[:5])}"
                        f"{' ...' if len(removed) > 5 else ''}",
                        {"removed": removed, "freed_bytes": freed, "budget_bytes": budget})
        if total - freed > budget and not self._budget_warned:
            self._budget_warned = True
            self._event("warning", "disk_budget_exceeded", f"the recordings being written alone exceed the disk "
                        f"budget of {budget / 1e6:.1f} MB in {self.directory}", {"budget_bytes": budget})

    # --- messages ----------------------------------------------------------------------------------------

    def _target(self) -> _File:
        return self.execution.file if self.execution is not None else self.rolling

    def _emit(self, ch: Channel, data: bytes, log_ns: int, publish_ns: int, seq: int | None = None) -> None:
        if ch.topic in self.config.exclude:
            return
        self._target().write(ch, data, log_ns, publish_ns, seq)
        self.stats["messages"] += 1
        self.stats["bytes"] += len(data)
        if self._live is not None:
            self._live.log(ch, data, log_ns)

    def handle(self, rel: str, payload: bytes, encoding: str | None, wall_ns: int, mono_s: float) -> None:
        """One sample on key `rel` (relative to the prefix, e.g. ``robot/state``)."""
        ch = channel_for_key(rel)
        if ch is None:
            return
        self._stream_mono_s = max(self._stream_mono_s, mono_s)
        try:
            if ch.topic in ("/fork/latent", "/fork/baseline"):
                self._on_command(ch, payload, encoding, wall_ns, mono_s)
                return
            d = meaning(ch.message, payload)
        except ProtoError as e:
            self.stats["bad"] += 1
            log.debug("unreadable sample on %s: %s", rel, e)
            return
        seq = d.get("seq")
        if type(seq) is int:
            last = self._seq_last.get(ch.topic)
            if last is not None and seq > last + 1:
                self.stats["seq_gaps"] += seq - last - 1
            self._seq_last[ch.topic] = seq
        else:
            seq = None
        stamp = d.get("stamp_s")
        publish_ns = int(stamp * 1e9) if isinstance(stamp, float) and stamp > 0 else wall_ns
        # the execution's state changes first: a trajectory the planner took for a new command opens its file
        cls = ch.message
        if cls is Event:
            self._on_event(d, mono_s)
        self._emit(ch, _JSON.encode(d), wall_ns, publish_ns, seq)
        if cls is ControllerState:
            self._on_controller(d, mono_s)
        elif cls is JointTrajectory:
            self._on_trajectory(JointTrajectory.from_dict(d), wall_ns)
        elif rel == "robot/state":
            self._on_robot_state(d, wall_ns, mono_s)

    def _on_command(self, ch: Channel, payload: bytes, encoding: str | None, wall_ns: int, mono_s: float) -> None:
        command = parse_fork_command(payload, encoding)
        try:
            text, b64 = payload.decode("utf-8"), ""
        except UnicodeDecodeError:
            text, b64 = "", base64.b64encode(payload).decode("ascii")
        meaning = command.to_dict()
        record = {"payload_text": text, "payload_base64": b64, "encoding": encoding or "", "command": meaning}
        kind = "baseline" if isinstance(command, BaselineCommand) else "latent"
        if self.execution is not None and self.execution.ended_mono_s is not None:
            self._end_hold()  # the motion had ended: a new command ends its hold, and starts its own file
        if self.execution is None:
            self._open_execution(kind, meaning, command.command_id, wall_ns, mono_s)
            self.execution.payload = (bytes(payload), encoding or "")
        else:
            self.execution.extra.setdefault("later_commands", "")
            self.execution.extra["later_commands"] += (" " if self.execution.extra["later_commands"] else "") + \
                (command.command_id or "(no id)")
        self._emit(ch, _JSON.encode(record), wall_ns, wall_ns)

    def _open_execution(self, kind: str, meaning: dict, command_id: str, wall_ns: int, mono_s: float) -> None:
        what = meaning.get("baseline") if kind == "baseline" else meaning.get("model") or "latent"
        f = self._new_file(command_id or f"{kind}-{what}", {"kind": "execution", "command_id": command_id})
        self.execution = Execution(f, kind, meaning, command_id, mono_s, _utc_name(wall_ns))

    def _on_event(self, ev: dict, mono_s: float) -> None:
        ex = self.execution
        d = ev["details"]
        if ev["service"] != "planner" or ex is None:
            return
        cid = str(d.get("command_id", ""))
        if ev["code"] == "trajectory_sent":
            tid = str(d.get("trajectory_id", ""))
            if ex.trajectory_id and tid != ex.trajectory_id:
                # the planner took a later command (it preempts): this execution is over, that one starts here
                self._end(ex, "preempted", f"the planner took command {cid or tid!r}", mono_s)
                self._close_execution()
                meaning = {k: d[k] for k in ("model", "latent", "baseline") if k in d}
                self._open_execution("latent" if d.get("strategy") == "learned" else "baseline", meaning, cid,
                                     self._wall_ns(), mono_s)
                ex = self.execution
            elif ex.trajectory_id or cid != ex.command_id:
                return
            ex.trajectory_id, ex.report = tid, dict(d)
            if tid in ex.pending:
                self._on_trajectory(*ex.pending.pop(tid))
            ex.pending.clear()
        elif cid == ex.command_id and not ex.trajectory_id and ev["level"] != "info" and ex.ended_mono_s is None:
            self._end(ex, "refused", f"{ev['code']}: {ev['message']}", mono_s)

    def _on_trajectory(self, msg: JointTrajectory, wall_ns: int) -> None:
        ex = self.execution
        if ex is None:
            return
        if not ex.trajectory_id:  # the planner sends the trajectory before its event says whose it is
            ex.pending[msg.trajectory_id] = (msg, wall_ns)
            return
        if msg.trajectory_id != ex.trajectory_id:
            return
        kin = self._kin
        ex.trajectory, ex.trajectory_wall_ns = msg, wall_ns
        ex.planned_tip = planned_tips(msg.q_rad, kin)
        tips = ex.planned_tip[0]
        self._emit(DERIVED_CHANNELS["scene"], self.scene.path("planned_tip_path", tips, wall_ns, (0.1, 0.5, 1.0, 1.0)),
                   wall_ns, wall_ns)

    def _on_controller(self, st: dict, mono_s: float) -> None:
        ex = self.execution
        if ex is None or not ex.trajectory_id or st["trajectory_id"] != ex.trajectory_id or ex.ended_mono_s is not None:
            return
        mode = st["mode"]
        if mode == "TRACKING":
            if ex.started_mono_s is None:
                ex.started_mono_s = mono_s
            e = np.asarray(st["tracking_error_rad"], dtype=np.float64)
            ex.tracking_sq += float(np.dot(e, e)) / len(e)
            ex.tracking_n += 1
            ex.tracking_max_rad = max(ex.tracking_max_rad, float(np.abs(e).max()))
        elif mode == "FAULT":
            self._end(ex, "fault", st["reason"], mono_s)
        elif mode in ("HOLD", "IDLE") and st["progress"] >= 1.0:
            self._end(ex, "done", st["reason"], mono_s)
        elif mode in ("HOLD", "IDLE") and ex.started_mono_s is not None:
            self._end(ex, "stopped", st["reason"], mono_s)

    def _on_robot_state(self, msg, wall_ns: int, mono_s: float) -> None:
        self._last_state_q = msg["q_rad"]
        if self.config.frames_hz > 0 and mono_s - self._last_frames >= 1.0 / self.config.frames_hz:
            self._last_frames = mono_s
            self._emit(DERIVED_CHANNELS["frames"], self.scene.transforms(msg["q_rad"], wall_ns), wall_ns, wall_ns)
        ex = self.execution
        if ex is None or ex.trajectory is None:
            return
        ex.states.append((wall_ns, msg["tip_position_m"], msg["tip_quat_wxyz"]))
        if ex.started_mono_s is None or ex.ended_mono_s is not None:
            return
        if mono_s - self._last_tip >= 1.0 / self.config.tip_path_hz:
            self._last_tip = mono_s
            ex.tip_path.append(msg["tip_position_m"])
        if mono_s - self._last_tip_pub >= 1.0 / self.config.tip_path_publish_hz and len(ex.tip_path) > 1:
            self._last_tip_pub = mono_s
            self._emit(DERIVED_CHANNELS["scene"], self.scene.path("executed_tip_path", ex.tip_path, wall_ns,
                                                                    (1.0, 0.4, 0.1, 1.0)), wall_ns, wall_ns)

    def _end(self, ex: Execution, outcome: str, reason: str, mono_s: float) -> None:
        if ex.ended_mono_s is None:
            ex.outcome, ex.reason, ex.ended_mono_s = outcome, reason, mono_s

    # --- what the adapter adds -----------------------------------------------------------------------

    def add_queried(self, ex: Execution, what: str, payload: bytes) -> None:
        """A reply the adapter got for an execution whose hold ended ("model/info", "model/trajectory",
        "planner/plan"); it goes into that execution's file."""
        if ex not in self.finishing:
            return
        ch = QUERIED_CHANNELS[what]
        try:
            msg = ch.message.decode(payload)
        except ProtoError as e:
            ex.extra[f"{what.replace('/', '_')}_error"] = str(e)
            return
        now = self._wall_ns()
        data = _JSON.encode(msg.to_dict())
        if ch.topic not in self.config.exclude:
            ex.file.write(ch, data, now, now)
            if self._live is not None:
                self._live.log(ch, data, now)
        if what == "model/info":
            info = msg.info
            ex.extra.update({"model": msg.model, "family": str(info.get("family", "")),
                             "weights_sha256": str(info.get("weights_sha256", "")),
                             "artifact_version": str(info.get("library_version", "")),
                             "model_source": str(info.get("source", ""))})

    def note(self, ex: Execution, key: str, value: str) -> None:
        if ex in self.finishing:
            ex.extra[key] = value

    def finish(self, ex: Execution) -> None:
        """The adapter is done with the hold's queries: close the execution's file."""
        if ex in self.finishing:
            self.finishing.remove(ex)
            self._close(ex)

    def _end_hold(self) -> None:
        """The open execution's hold is over (its time, or a new command): the stream goes elsewhere from now;
        the adapter's queries (where it asks any) go into its file, then `finish` closes it."""
        ex, self.execution = self.execution, None
        if ex is None:
            return
        if self._on_hold_end is not None and ex.outcome in ("done", "stopped", "fault"):
            self.finishing.append(ex)
            self._on_hold_end(ex)
        else:
            self._close(ex)

    def _close_execution(self) -> None:
        ex, self.execution = self.execution, None
        if ex is not None:
            self._close(ex)

    def _close(self, ex: Execution) -> None:
        if ex.tip_path:
            now = self._wall_ns()
            ex.file.write(DERIVED_CHANNELS["scene"], self.scene.path("executed_tip_path", ex.tip_path, now,
                                                                      (1.0, 0.4, 0.1, 1.0)), now, now)
        self._close_file(ex.file, {EXECUTION_METADATA: ex.summary()})
        # who ran the command (the trials runner, the demo) learns which file holds it, on any host
        self._event("info", "recording_written", f"recorded {ex.command_id or ex.trajectory_id or 'a command'} "
                    f"({ex.outcome or 'unfinished'}) in {ex.file.path}",
                    {"file": str(ex.file.path), "command_id": ex.command_id, "trajectory_id": ex.trajectory_id,
                     "outcome": ex.outcome or "unfinished"})

    # --- time --------------------------------------------------------------------------------------------

    def tick(self, mono_s: float | None = None) -> None:
        """Timeouts, the end of holds, rotation. `mono_s`: the time now; None while samples wait to be written:
        then the receive time of the last one written, so a writer that fell behind never times out an
        execution whose trajectory is still in its queue."""
        now = self._stream_mono_s if mono_s is None else mono_s
        ex = self.execution
        if ex is not None:
            if ex.ended_mono_s is None and not ex.trajectory_id and now - ex.opened_mono_s > self.config.plan_timeout_s:
                self._end(ex, "no_trajectory", f"no trajectory within {self.config.plan_timeout_s:g} s of the "
                          "command", now)
            elif ex.ended_mono_s is None and now - ex.opened_mono_s > self.config.max_execution_s:
                self._end(ex, "too_long", f"still running after {self.config.max_execution_s:g} s", now)
            if ex.ended_mono_s is not None:
                wait = self.config.hold_s if ex.outcome in ("done", "stopped", "fault") else 0.0
                if now - ex.ended_mono_s >= wait:
                    self._end_hold()
        for f in (self.rolling, self.execution.file if self.execution is not None else None, *self._files(self.finishing)):
            if f is not None:
                f.flush()
        if now - self._budget_checked >= 5.0:  # the files being written grow too
            self._budget_checked = now
            self.enforce_budget()
        if now - self._rolling_since >= self.config.rolling_s:
            old = self.rolling
            self._open_rolling()
            self._close_file(old, {})

    def close(self) -> None:
        """Finish every open file (an execution still open is marked as cut short)."""
        ex = self.execution
        if ex is not None:
            if not ex.outcome:
                ex.outcome, ex.reason = "recorder_stopped", "the recorder stopped during the execution"
            self._close_execution()
        for ex in list(self.finishing):
            self.finish(ex)
        if self.rolling is not None:
            f, self.rolling = self.rolling, None
            self._close_file(f, {})
