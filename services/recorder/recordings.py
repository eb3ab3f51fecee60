"""Reading recordings back: `curvvae recordings list`, `curvvae recordings show FILE` and `curvvae replay FILE`.

A recording is read with the `mcap` package. A file the recorder did not finish (it was killed) has no
summary: it is read record by record up to its last complete chunk, and said to be incomplete.

Replay sends the recorded command again, the way `curvvae send --wait` does, and compares the new execution
with the recorded one:

- the model server's learned waypoints, asked the same way the recorder asked: equal bit for bit (the same
  weights, by their sha256, are required before anything is sent);
- the plan, as the planner's dry run gives it once the hold ends: the learned part's fork-tip targets to
  1e-9 m. Its timing (from the learned start) is reported, not held to that: the time law follows the
  joint-space path, and the joint angles (like the approach) are solved from wherever the arm is when the
  command arrives, which is never the same twice to the last bit;
- the executed fork-tip path over the learned part, timed from its start: RMS distance within a stated
  tolerance (0.5 mm by default).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from curvvae_proto.messages import JointTrajectory, PlanReply, RobotState, TrajectoryReply
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from .core import EXECUTION_METADATA
from .figures import GOALS, SETTLE_S, planned_tips, tip_figures

__all__ = ["Recording", "RecordingError", "read", "list_rows", "show", "compare"]

PLAN_TOLERANCE = 1e-9
TIP_TOLERANCE_MM = 0.5


class RecordingError(ValueError):
    """A file that is no recording, or not the recording asked for; says which file and why."""


@dataclasses.dataclass
class Recording:
    path: Path
    complete: bool
    metadata: dict[str, dict[str, str]]
    messages: dict[str, list[tuple[int, bytes]]]  # topic -> [(log time ns, data)]
    schemas: dict[str, tuple[str, str]]  # topic -> (schema name, schema encoding)

    @property
    def execution(self) -> dict[str, str]:
        return self.metadata.get(EXECUTION_METADATA, {})

    @property
    def kind(self) -> str:
        return self.metadata.get("recording", {}).get("kind", "")

    def json(self, topic: str) -> list[dict]:
        return [json.loads(d) for _, d in self.messages.get(topic, [])]

    def first(self, topic: str) -> dict | None:
        m = self.messages.get(topic)
        return json.loads(m[0][1]) if m else None

    def command(self) -> tuple[str, dict]:
        """(key, the command channel's record) of an execution recording."""
        for key in ("fork/latent", "fork/baseline"):
            rec = self.first("/" + key)
            if rec is not None:
                return key, rec
        raise RecordingError(f"{self.path}: holds no command (a {self.kind or 'rolling'} file, not an execution's)")

    def report(self) -> dict:
        for ev in self.json("/events/planner"):
            if ev["code"] == "trajectory_sent":
                return ev["details"]
        return json.loads(self.execution.get("report", "{}") or "{}")

    def trajectory(self) -> tuple[int, JointTrajectory] | None:
        m = self.messages.get("/controller/trajectory")
        if not m:
            return None
        tid = self.execution.get("trajectory_id") or self.report().get("trajectory_id")
        for t, d in m:
            traj = JointTrajectory.from_dict(json.loads(d))
            if not tid or traj.trajectory_id == tid:
                return t, traj
        return None

    def states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Robot states: receive times (s), joint angles, tip positions, tip quaternions."""
        rows = self.messages.get("/robot/state", [])
        s = [json.loads(d) for _, d in rows]
        return (np.array([t for t, _ in rows], dtype=np.float64) * 1e-9, np.array([x["q_rad"] for x in s]),
                np.array([x["tip_position_m"] for x in s]), np.array([x["tip_quat_wxyz"] for x in s]))

    def figures(self) -> dict[str, float]:
        got = self.trajectory()
        if got is None or not self.messages.get("/robot/state"):
            return {}
        t0, traj = got
        t, _, p, quat = self.states()
        p_plan, quat_plan = planned_tips(traj.q_rad)
        return tip_figures(t0 * 1e-9, traj.time_to_goal_s, int(self.report().get("n_approach", 0)), p_plan,
                           quat_plan, t, p, quat)


def read(path: str | Path, topics: set[str] | None = None, metadata_only: bool = False) -> Recording:
    """Read a recording (only `topics` where given; only its metadata where asked and the file is complete)."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    messages: dict[str, list] = {}
    schemas: dict[str, tuple[str, str]] = {}
    metadata: dict[str, dict[str, str]] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            reader.get_header()
            summary = reader.get_summary()
            if summary is None:
                raise ValueError("no summary")
            for ch in summary.channels.values():
                sc = summary.schemas.get(ch.schema_id)
                schemas[ch.topic] = (sc.name, sc.encoding) if sc else ("", "")
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            if not metadata_only:
                for _, ch, msg in reader.iter_messages(topics=sorted(topics) if topics else None):
                    messages.setdefault(ch.topic, []).append((msg.log_time, msg.data))
        return Recording(path, True, metadata, messages, schemas)
    except Exception as e:
        first_error = e
    # no summary (the recorder was killed) or a torn end: every record up to the last complete chunk
    channels: dict[int, str] = {}
    schema_rows: dict[int, tuple[str, str]] = {}
    n = 0
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f).records:
                n += 1
                kind = type(record).__name__
                if kind == "Schema":
                    schema_rows[record.id] = (record.name, record.encoding)
                elif kind == "Channel":
                    channels[record.id] = record.topic
                    schemas[record.topic] = schema_rows.get(record.schema_id, ("", ""))
                elif kind == "Message":
                    topic = channels.get(record.channel_id)
                    if topic is not None and (not topics or topic in topics):
                        messages.setdefault(topic, []).append((record.log_time, record.data))
                elif kind == "Metadata":
                    metadata[record.name] = dict(record.metadata)
    except Exception:
        pass  # the torn last chunk
    if n == 0:
        raise RecordingError(f"{path}: not an MCAP file ({type(first_error).__name__}: {first_error})")
    for rows in messages.values():
        rows.sort(key=lambda r: r[0])
    return Recording(path, False, metadata, messages, schemas)


# --- list and show -------------------------------------------------------------------------------------


def _what(rec: Recording) -> tuple[str, str]:
    """(model, latent or baseline) of an execution recording, from its metadata."""
    ex = rec.execution
    try:
        cmd = json.loads(ex.get("command", "{}") or "{}")
    except ValueError:
        cmd = {}
    if "baseline" in cmd:
        return "-", f"baseline {cmd['baseline']}"
    latent = cmd.get("latent")
    return (ex.get("model") or cmd.get("model") or "(default)",
            "[" + ", ".join(f"{v:.2f}" for v in latent) + "]" if latent else "")


def list_rows(directory: Path) -> list[dict[str, Any]]:
    """One row per recording in `directory`, oldest first."""
    rows = []
    for path in sorted(Path(directory).glob("*.mcap")):
        try:
            rec = read(path, metadata_only=True)
        except RecordingError as e:
            rows.append({"file": path.name, "error": str(e)})
            continue
        ex = rec.execution
        figures = json.loads(ex.get("figures", "{}") or "{}")
        model, what = _what(rec) if ex else ("", "")
        rows.append({"file": path.name, "when": ex.get("opened_utc") or rec.metadata.get("recording", {}).get(
            "started_utc", ""), "kind": rec.kind or ("execution" if ex else "?"), "model": model, "latent": what,
            "outcome": ex.get("outcome", "") if ex else ("" if rec.complete else "incomplete"),
            "complete": rec.complete, "figures": figures,
            "weights_sha256": ex.get("weights_sha256", ""), "size_bytes": path.stat().st_size})
    return rows


def print_list(rows: list[dict]) -> None:
    print(f"{'when (UTC)':<20} {'model':<16} {'latent / baseline':<26} {'outcome':<15} {'tip RMS mm':>10} "
          f"{'max mm':>7} {'RMS deg':>8}  file")
    for r in rows:
        if "error" in r:
            print(f"{'':<20} {'':<16} {'':<26} {'unreadable':<15} {'':>10} {'':>7} {'':>8}  {r['file']}: {r['error']}")
            continue
        if r["kind"] == "rolling":
            continue
        f = r["figures"]
        num = lambda k, w: f"{f[k]:>{w}.2f}" if k in f else f"{'-':>{w}}"  # noqa: E731
        outcome = r["outcome"] + ("" if r["complete"] else " (cut)")
        print(f"{r['when'][:20]:<20} {r['model'][:16]:<16} {r['latent'][:26]:<26} {outcome[:15]:<15} "
              f"{num('rms_mm', 10)} {num('max_mm', 7)} {num('rms_deg', 8)}  {r['file']}")
    rolling = [r for r in rows if r.get("kind") == "rolling"]
    if rolling:
        print(f"(and {len(rolling)} rolling file(s) of what happened between executions)")


def show(path: Path, out: Path | None = None) -> dict[str, Any]:
    """The figures of one recording from the file alone, and the demo's plots (written to `out`)."""
    rec = read(path)
    ex = rec.execution
    key, command = rec.command()
    figures = rec.figures()
    counts = {t: len(v) for t, v in sorted(rec.messages.items())}
    info = rec.first("/model/info")
    ctl = rec.json("/controller/state")
    traj = rec.trajectory()
    tid = traj[1].trajectory_id if traj else ""
    err = np.array([c["tracking_error_rad"] for c in ctl if c["trajectory_id"] == tid and c["mode"] == "TRACKING"])
    result = {"file": str(path), "complete": rec.complete, "kind": key.split("/")[1], "command": command["command"],
              "model": (info or {}).get("model", ""), "family": ((info or {}).get("info") or {}).get("family", ""),
              "weights_sha256": ((info or {}).get("info") or {}).get("weights_sha256", ""),
              "outcome": ex.get("outcome", "" if rec.complete else "incomplete"), "reason": ex.get("reason", ""),
              "trajectory_id": tid, "figures": figures, "goals": GOALS,
              "tracking_rms_deg_per_joint": np.degrees(np.sqrt(np.mean(err ** 2, axis=0))).tolist() if len(err) else [],
              "messages": counts, "plots": []}
    if out is not None and traj is not None and figures:
        result["plots"] = [str(p) for p in _plots(rec, out)]
    return result


def print_show(r: dict) -> None:
    c = r["command"]
    print(f"{r['file']}{'' if r['complete'] else '  (incomplete: the recorder stopped before finishing it)'}")
    what = f"baseline {c.get('baseline')}" if r["kind"] == "baseline" else f"latent {c.get('latent')}"
    print(f"  command      {what}, id {c.get('command_id')!r}")
    if r["model"]:
        print(f"  model        {r['model']} ({r['family']}), weights sha256 {r['weights_sha256'][:16]}...")
    print(f"  outcome      {r['outcome']}{': ' + r['reason'] if r['reason'] else ''}")
    f = r["figures"]
    if f:
        print(f"  planned      {f['planned_s']:.2f} s")
        print(f"  fork tip     RMS {f['rms_mm']:.2f} mm (goal <= {GOALS['rms_mm']}), max {f['max_mm']:.2f} mm "
              f"(<= {GOALS['max_mm']}), final {f['final_mm']:.2f} mm (<= {GOALS['final_mm']})")
        print(f"  orientation  RMS {f['rms_deg']:.2f} deg (<= {GOALS['rms_deg']}), max {f['max_deg']:.2f} deg, "
              f"final {f['final_deg']:.2f} deg")
    if r["tracking_rms_deg_per_joint"]:
        print("  joint tracking RMS (deg) " + " ".join(f"{v:.3f}" for v in r["tracking_rms_deg_per_joint"]))
    print("  messages     " + ", ".join(f"{t} {n}" for t, n in r["messages"].items()))
    for p in r["plots"]:
        print(f"  plot         {p}")


def _plots(rec: Recording, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    stem = rec.path.stem
    t0n, traj = rec.trajectory()
    t0 = t0n * 1e-9
    n_app = int(rec.report().get("n_approach", 0))
    ttg = traj.time_to_goal_s
    p_plan = planned_tips(traj.q_rad[n_app:])[0]
    t, _, p, _ = rec.states()
    sel = (t >= t0) & (t <= t0 + ttg[-1] + SETTLE_S)
    files = []
    fig = plt.figure(figsize=(11, 4.2))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(*(p_plan * 1e3).T, "o-", ms=2.5, label="planned (learned waypoints)")
    ax.plot(*(p[sel] * 1e3).T, "-", lw=1, label="executed")
    ax.set_xlabel("x (mm)"), ax.set_ylabel("y (mm)"), ax.set_zlabel("z (mm)")
    ax.set_title(f"fork tip, {stem}", fontsize=8)
    ax.legend(fontsize=7)
    ax2 = fig.add_subplot(1, 2, 2)
    for k, axis in enumerate("xyz"):
        ax2.plot(ttg[n_app:], p_plan[:, k] * 1e3, "o", ms=2.5, label=f"{axis} planned")
        ax2.plot(t[sel] - t0, p[sel, k] * 1e3, "-", lw=1, label=f"{axis} executed")
    ax2.set_xlabel("time since the trajectory arrived (s)"), ax2.set_ylabel("mm"), ax2.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    files.append(out / f"{stem}_fork_tip.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    rows = [(tt * 1e-9, json.loads(d)) for tt, d in rec.messages.get("/controller/state", [])]
    rows = [(tt, c) for tt, c in rows if c["trajectory_id"] == traj.trajectory_id]
    if rows:
        tc = np.array([r[0] for r in rows]) - t0
        err = np.degrees(np.array([r[1]["tracking_error_rad"] for r in rows]))
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for j in range(err.shape[1]):
            ax.plot(tc, err[:, j], lw=1, label=f"joint {j + 1}")
        ax.set_xlabel("time since the trajectory arrived (s)"), ax.set_ylabel("tracking error q_cmd - q (deg)")
        ax.set_title(f"joint tracking, {stem}", fontsize=8), ax.legend(fontsize=7, ncol=4)
        fig.tight_layout()
        files.append(out / f"{stem}_joint_tracking.png")
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
    return files


# --- replay --------------------------------------------------------------------------------------------


def learned_tip_path(t0_s: float, traj: JointTrajectory, n_approach: int, t_s: np.ndarray,
                     p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The executed fork-tip positions over the learned part, with times from the learned part's start."""
    start = t0_s + float(traj.time_to_goal_s[n_approach])
    end = t0_s + float(traj.time_to_goal_s[-1]) + SETTLE_S
    sel = (t_s >= start) & (t_s <= end)
    return t_s[sel] - start, p[sel]


def tip_rms_diff_mm(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> float:
    """RMS distance (mm) between two timed tip paths, `b` interpolated at `a`'s times where both cover them."""
    (ta, pa), (tb, pb) = a, b
    if len(ta) < 2 or len(tb) < 2:
        return float("nan")
    keep = (ta >= tb[0]) & (ta <= tb[-1])
    pb_at = np.stack([np.interp(ta[keep], tb, pb[:, k]) for k in range(3)], axis=1)
    return float(np.sqrt(np.mean(np.sum((pa[keep] - pb_at) ** 2, axis=1))) * 1e3)


def plan_diff(a: PlanReply, b: PlanReply) -> tuple[float, float]:
    """The learned part's largest differences: its fork-tip targets (m), and its times from its start (s)."""
    na, nb = a.n_approach, b.n_approach
    ta, tb = a.tip_position_m[na:], b.tip_position_m[nb:]
    if ta.shape != tb.shape:
        return float("inf"), float("inf")
    ga = a.time_to_goal_s[na:] - a.time_to_goal_s[na]
    gb = b.time_to_goal_s[nb:] - b.time_to_goal_s[nb]
    return float(np.abs(ta - tb).max()), float(np.abs(ga - gb).max())


def compare(recorded: Recording, reply: TrajectoryReply | None, plan: PlanReply | None,
            new_path: tuple[np.ndarray, np.ndarray], tolerance_mm: float) -> dict[str, Any]:
    """The replay's verdicts: the learned waypoints, the plan, the executed tip path."""
    out: dict[str, Any] = {"tolerance_mm": tolerance_mm, "plan_tolerance": PLAN_TOLERANCE}
    old_reply = recorded.first("/model/trajectory")
    if reply is not None and old_reply is not None:
        old = TrajectoryReply.from_dict(old_reply)
        out["waypoints_identical"] = bool(np.array_equal(old.poses, reply.poses) and np.array_equal(old.t_s, reply.t_s)
                                          and old.poses.tobytes() == reply.poses.tobytes())
    else:
        out["waypoints_identical"] = None  # a baseline has none (or the recording lacks them)
    old_plan = recorded.first("/planner/plan")
    tips, times = plan_diff(PlanReply.from_dict(old_plan), plan) if plan is not None and old_plan else (None, None)
    out["plan_max_diff"], out["plan_timing_max_diff_s"] = tips, times
    got = recorded.trajectory()
    if got is not None:
        t, _, p, _ = recorded.states()
        old_path = learned_tip_path(got[0] * 1e-9, got[1], int(recorded.report().get("n_approach", 0)), t, p)
        out["tip_rms_diff_mm"] = tip_rms_diff_mm(new_path, old_path)
    else:
        out["tip_rms_diff_mm"] = None
    out["ok"] = (out["waypoints_identical"] is not False
                 and out["plan_max_diff"] is not None and out["plan_max_diff"] <= PLAN_TOLERANCE
                 and out["tip_rms_diff_mm"] is not None and out["tip_rms_diff_mm"] <= tolerance_mm)
    return out


class _Follower:
    """The new execution as the recorder sees it: the trajectory's arrival and the robot's states (receive times)."""

    def __init__(self, session, keys) -> None:
        self.lock = threading.Lock()
        self.trajectories: dict[str, tuple[float, JointTrajectory]] = {}
        self.states: list[tuple[float, np.ndarray]] = []
        self._subs = [session.declare_subscriber(keys.controller_trajectory, self._on_trajectory),
                      session.declare_subscriber(keys.robot_state, self._on_state)]

    def _on_trajectory(self, sample) -> None:
        t = time.time_ns() * 1e-9
        try:
            m = JointTrajectory.decode(sample.payload.to_bytes())
        except Exception:
            return
        with self.lock:
            self.trajectories[m.trajectory_id] = (t, m)

    def _on_state(self, sample) -> None:
        t = time.time_ns() * 1e-9
        try:
            m = RobotState.decode(sample.payload.to_bytes())
        except Exception:
            return
        with self.lock:
            self.states.append((t, m.tip_position_m))

    def close(self) -> None:
        from services.runtime.session import undeclare_all

        undeclare_all(self._subs)

    def path(self, trajectory_id: str, n_approach: int) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            t0, traj = self.trajectories[trajectory_id]
            rows = list(self.states)
        return learned_tip_path(t0, traj, n_approach, np.array([r[0] for r in rows]), np.array([r[1] for r in rows]))


class ReplayRefused(RuntimeError):
    """The recording cannot be replayed here: its model is not served, or not with its weights."""


def replay(path: Path, session, keys, timeout_s: float, tolerance_mm: float, query_timeout_s: float = 10.0,
           ask=None) -> dict[str, Any]:
    """Send the recorded command again, follow it, and compare (module docstring). Raises ReplayRefused."""
    from curvvae_proto.messages import BaselineCommand, ErrorReply, LatentCommand, ModelInfo, TrajectoryRequest

    from services.system.send import (Execution, baseline_text, controller_holds, latent_text, planner_subscribed,
                                      put_latent)

    rec = read(path)
    key, record = rec.command()
    ask = ask or (lambda k, payload=None: _ask(session, k, payload, query_timeout_s))
    recorded_info = rec.first("/model/info")
    new_id = f"{(record['command'].get('command_id') or 'replay')[:100]}-replay-{uuid.uuid4().hex[:6]}"
    if key == "fork/latent":
        cmd = LatentCommand.from_dict(record["command"])
        if recorded_info is None:
            raise ReplayRefused(f"{path} does not say which model weights made it (no /model/info: "
                                f"{'the file is incomplete' if not rec.complete else 'the model server did not answer'})")
        model = recorded_info["model"]
        sha = recorded_info["info"].get("weights_sha256", "")
        got = ask(keys.model_info(model))
        if got is None:
            raise ReplayRefused(f"no model server answered for model {model!r} within {query_timeout_s:g} s")
        ok, payload = got
        if not ok:
            try:
                err = ErrorReply.decode(payload)
                why = f"{err.code}: {err.message}"
            except Exception:
                why = payload[:200].decode("utf-8", "replace")
            raise ReplayRefused(f"model {model!r} of {path.name} is no longer served ({why})")
        served = ModelInfo.decode(payload).info.get("weights_sha256", "")
        if served != sha:
            raise ReplayRefused(f"model {model!r} is served with other weights (sha256 {served[:12]}..., the "
                                f"recording's {sha[:12]}...): its learned waypoints would not be the recorded ones")
        text = latent_text(cmd.latent.tolist(), cmd.model, cmd.duration_s, new_id, cmd.fastest)
    else:
        cmd = BaselineCommand.from_dict(record["command"])
        if any(getattr(cmd, f) is not None for f in ("prong_deg", "line_deg", "azimuth_deg", "insertion_depth_m",
                                                      "lift_height_m")):
            d = {k: v for k, v in cmd.to_dict().items() if v is not None and k != "command_id"}
            d["id"] = new_id
            text = json.dumps(d)
        else:
            text = baseline_text(cmd.baseline, cmd.duration_s, new_id, cmd.fastest)
    follower = _Follower(session, keys)
    try:
        with Execution(session, new_id, keys) as ex:
            if not planner_subscribed(session, 5.0, keys, key=getattr(keys, key.replace("/", "_"))):
                raise ReplayRefused("no planner is subscribed to " + key + ": is the stack up?")
            if not controller_holds(session, 30.0, keys):
                raise ReplayRefused("the controller does not hold within 30 s (an arm that moves, or no controller): "
                                    "nothing was sent")
            ex.mark_sent()
            put_latent(session, text, keys, key=getattr(keys, key.replace("/", "_")))
            outcome = ex.wait(timeout_s)
        if not outcome.ok:
            return {"ok": False, "file": str(path), "sent": text, "stage": outcome.stage, "message": outcome.message}
        time.sleep(SETTLE_S + 0.2)
        n_app = int(outcome.plan.get("n_approach", 0))
        new_path = follower.path(outcome.trajectory_id, n_app)
    finally:
        follower.close()
    reply = None
    if key == "fork/latent":
        n = int(outcome.plan.get("waypoints", 0)) - n_app
        duration = outcome.plan.get("requested_duration_s") or cmd.duration_s
        req = TrajectoryRequest(latents=np.asarray([cmd.latent]), model=recorded_info["model"], n_waypoints=n,
                                request_id=new_id, **({"duration_s": float(duration)} if duration else {}))
        got = ask(keys.model_trajectory(recorded_info["model"]), req.encode())
        if got is not None and got[0]:
            reply = TrajectoryReply.decode(got[1])
    got = ask(keys.planner_plan, text.encode())
    plan = PlanReply.decode(got[1]) if got is not None and got[0] else None
    result = compare(rec, reply, plan, new_path, tolerance_mm)
    result.update({"file": str(path), "sent": text, "trajectory_id": outcome.trajectory_id,
                   "message": outcome.message})
    return result


def _ask(session, key: str, payload: bytes | None, timeout_s: float) -> tuple[bool, bytes] | None:
    import zenoh

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        kwargs = {"payload": payload, "encoding": zenoh.Encoding.ZENOH_BYTES} if payload is not None else {}
        for r in session.get(key, timeout=max(0.5, deadline - time.monotonic()), **kwargs):
            if r.ok is not None:
                return True, r.ok.payload.to_bytes()
            return False, r.err.payload.to_bytes()
        time.sleep(0.2)
    return None


class Written:
    """The recorder's `recording_written` events, by command id: which file holds an execution (any host)."""

    def __init__(self, session, keys, service: str = "recorder") -> None:
        self._cv = threading.Condition()
        self.files: dict[str, str] = {}
        self._sub = session.declare_subscriber(keys.events(service), self._on_event)

    def _on_event(self, sample) -> None:
        from curvvae_proto.messages import Event

        try:
            ev = Event.decode(sample.payload.to_bytes())
        except Exception:
            return
        if ev.code == "recording_written" and ev.details.get("command_id"):
            with self._cv:
                self.files[str(ev.details["command_id"])] = str(ev.details.get("file", ""))
                self._cv.notify_all()

    def wait(self, command_id: str, timeout_s: float) -> str:
        """The file of `command_id` once the recorder has finished it; "" if none within `timeout_s`."""
        with self._cv:
            self._cv.wait_for(lambda: command_id in self.files, timeout=timeout_s)
            return self.files.get(command_id, "")

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass
