"""`curvvae demo`: the whole system, a model's learned strategies executed one after another, measured.

Starts the four services (a private stack: its own ports, nothing else
needed), reads the latents for start tilts stored with the served model
(found by `curvvae latent-search`: 30°, 45° and 60° for the shipped CurvVAE,
30° and 45° for `banana-authors`), and for each one: puts it on
fork/latent exactly as z_put would, follows the execution, and measures the
fork tip against the plan at every learned waypoint's time. Then it prints a
table, saves plots and sim snapshots as PNG in the output folder, shuts the
system down, and exits non-zero if an execution failed. The stack's recorder
leaves one MCAP file per execution in `recordings/` of the output folder.

"Planned" is the forward kinematics of the joint waypoints the planner sent
(so the figures measure execution, not the IK's sub-millimetre residual);
"executed" is the sim robot's fork-tip pose at the same instant.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

import numpy as np

from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import ControllerState, JointTrajectory, RobotState, Snapshot
from services.recorder.figures import GOALS, SETTLE_S


@dataclasses.dataclass
class Run:
    tilt_deg: float
    latent: list[float]
    ok: bool = False
    message: str = ""
    trajectory_id: str = ""
    planned_s: float = float("nan")
    rms_mm: float = float("nan")
    max_mm: float = float("nan")
    rms_deg: float = float("nan")
    max_deg: float = float("nan")
    final_mm: float = float("nan")
    final_deg: float = float("nan")
    recording: str = ""  # the recorder's MCAP file of this execution

    def meets_goals(self) -> bool:
        return self.ok and all(getattr(self, k) <= v for k, v in GOALS.items())


class Recorder:
    """Everything the demo needs to judge an execution, recorded from the network as it happens."""

    def __init__(self, session, keys):
        self.lock = threading.Lock()
        self.states: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []  # stamp, q, tip p, tip quat
        self.controller: list[tuple[float, str, str, np.ndarray, np.ndarray]] = []  # stamp, mode, id, q_cmd, err
        self.trajectories: dict[str, tuple[float, JointTrajectory]] = {}  # id -> (arrival monotonic, message)
        self._subs = [session.declare_subscriber(keys.robot_state, self._on_state),
                      session.declare_subscriber(keys.controller_state, self._on_controller),
                      session.declare_subscriber(keys.controller_trajectory, self._on_trajectory)]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()

    def _on_state(self, sample) -> None:
        try:
            m = RobotState.decode(sample.payload.to_bytes())
        except ProtoError:
            return
        with self.lock:
            self.states.append((m.stamp_s, m.q_rad, m.tip_position_m, m.tip_quat_wxyz))

    def _on_controller(self, sample) -> None:
        try:
            m = ControllerState.decode(sample.payload.to_bytes())
        except ProtoError:
            return
        with self.lock:
            self.controller.append((m.stamp_s, m.mode, m.trajectory_id, m.q_cmd_rad, m.tracking_error_rad))

    def _on_trajectory(self, sample) -> None:
        arrived = time.monotonic()
        try:
            m = JointTrajectory.decode(sample.payload.to_bytes())
        except ProtoError:
            return
        with self.lock:
            self.trajectories[m.trajectory_id] = (arrived, m)

    def wait_holding(self, timeout_s: float) -> bool:
        """Until the controller's latest state is IDLE or HOLD (and at least one state came)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                mode = self.controller[-1][1] if self.controller else None
            if mode in ("IDLE", "HOLD"):
                time.sleep(0.1)  # the planner's view of the controller catches up too
                return True
            time.sleep(0.02)
        return False

    def wait_states_until(self, stamp_s: float, timeout_s: float) -> bool:
        """Until a robot state stamped at or after stamp_s has arrived (the sim's clock is this machine's
        monotonic clock), so a measurement never reads a state older than the instant it asks about."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.states and self.states[-1][0] >= stamp_s:
                    return True
            time.sleep(0.02)
        return False

    def states_array(self):
        with self.lock:
            rows = list(self.states)
        t = np.array([r[0] for r in rows])
        return t, np.array([r[1] for r in rows]), np.array([r[2] for r in rows]), np.array([r[3] for r in rows])


def _quat_angle_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    dot = np.abs(np.sum(q1 * q2, axis=-1)) / (np.linalg.norm(q1, axis=-1) * np.linalg.norm(q2, axis=-1))
    return np.degrees(2 * np.arccos(np.clip(dot, -1.0, 1.0)))


def measure(run: Run, rec: Recorder, kin, n_approach: int) -> dict:
    """Fork-tip error at each learned waypoint's time, and the final error after settling."""
    from curvvae.robot.kinematics import quat_wxyz

    t0, traj = rec.trajectories[run.trajectory_id]
    t, q, p, quat = rec.states_array()
    ttg = traj.time_to_goal_s
    idx = np.arange(n_approach, len(ttg))  # the learned trajectory's waypoints
    targets = [kin.tip_pose(traj.q_rad[i]) for i in idx]
    p_plan = np.array([M.translation for M in targets])
    q_plan = np.array([quat_wxyz(M.rotation) for M in targets])
    at = np.clip(np.searchsorted(t, t0 + ttg[idx]), 0, len(t) - 1)
    err_mm = np.linalg.norm(p[at] - p_plan, axis=1) * 1e3
    err_deg = _quat_angle_deg(quat[at], q_plan)
    end = min(int(np.searchsorted(t, t0 + ttg[-1] + SETTLE_S)), len(t) - 1)
    run.planned_s = float(ttg[-1])
    run.rms_mm, run.max_mm = float(np.sqrt(np.mean(err_mm ** 2))), float(err_mm.max())
    run.rms_deg, run.max_deg = float(np.sqrt(np.mean(err_deg ** 2))), float(err_deg.max())
    run.final_mm = float(np.linalg.norm(p[end] - p_plan[-1]) * 1e3)
    run.final_deg = float(_quat_angle_deg(quat[end], q_plan[-1]))
    return {"t_plan": t0 + ttg[idx], "p_plan": p_plan, "t": t, "p": p, "t0": t0, "t_end": t0 + ttg[-1] + SETTLE_S}


def _plots(out: Path, run: Run, m: dict, rec: Recorder) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    name = f"tilt{int(round(run.tilt_deg))}"
    files = []
    sel = (m["t"] >= m["t0"]) & (m["t"] <= m["t_end"])
    fig = plt.figure(figsize=(11, 4.2))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(*(m["p_plan"] * 1e3).T, "o-", ms=2.5, label="planned (learned waypoints)")
    ax.plot(*(m["p"][sel] * 1e3).T, "-", lw=1, label="executed")
    ax.set_xlabel("x (mm)"), ax.set_ylabel("y (mm)"), ax.set_zlabel("z (mm)")
    ax.set_title(f"fork tip, {run.tilt_deg:g}° strategy")
    ax.legend(fontsize=7)
    ax2 = fig.add_subplot(1, 2, 2)
    for k, axis in enumerate("xyz"):
        ax2.plot(m["t_plan"] - m["t0"], m["p_plan"][:, k] * 1e3, "o", ms=2.5, label=f"{axis} planned")
        ax2.plot(m["t"][sel] - m["t0"], m["p"][sel, k] * 1e3, "-", lw=1, label=f"{axis} executed")
    ax2.set_xlabel("time since the trajectory arrived (s)"), ax2.set_ylabel("mm"), ax2.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    files.append(out / f"{name}_fork_tip.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    with rec.lock:
        rows = [r for r in rec.controller if r[2] == run.trajectory_id]
    if rows:
        tc = np.array([r[0] for r in rows]) - m["t0"]
        err = np.degrees(np.array([r[4] for r in rows]))
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for j in range(err.shape[1]):
            ax.plot(tc, err[:, j], lw=1, label=f"joint {j + 1}")
        ax.set_xlabel("time since the trajectory arrived (s)"), ax.set_ylabel("tracking error q_cmd - q (deg)")
        ax.set_title(f"joint tracking, {run.tilt_deg:g}° strategy"), ax.legend(fontsize=7, ncol=4)
        fig.tight_layout()
        files.append(out / f"{name}_joint_tracking.png")
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
    return files


def _snapshot(session, keys, path: Path) -> Path | None:
    for r in session.get(keys.robot_snapshot, timeout=10.0):
        if r.ok is not None:
            try:
                snap = Snapshot.decode(r.ok.payload.to_bytes())
            except ProtoError:
                return None
            path.write_bytes(snap.png)
            return path
    return None


def _snapshot_at(session, keys, path: Path, when_s: float, taken: list) -> threading.Thread:
    def go():
        time.sleep(max(0.0, when_s - time.monotonic()))
        taken.append(_snapshot(session, keys, path))

    th = threading.Thread(target=go, daemon=True)
    th.start()
    return th


def _execute(session, keys, rec: Recorder, kin, out: Path, run: Run, timeout_s: float) -> list[Path]:
    """Put one latent as z_put would, follow it, snapshot its lowest point, measure and plot it."""
    from .send import Execution, latent_text, put_latent

    rec.wait_holding(30.0)  # one after another: the planner refuses a latent while the arm moves
    cid = f"demo-tilt{int(round(run.tilt_deg))}"
    shots: list = []
    waiter = None
    with Execution(session, cid, keys) as ex:
        ex.mark_sent()
        put_latent(session, latent_text(run.latent, command_id=cid), keys)
        # a snapshot at the learned motion's lowest point, once the trajectory is known
        tid = ex.wait_for_trajectory(10.0)
        deadline = time.monotonic() + 5.0
        while tid and tid not in rec.trajectories and time.monotonic() < deadline:
            time.sleep(0.01)
        if tid in rec.trajectories:
            t0, traj = rec.trajectories[tid]
            n_app = int(ex.plan.get("n_approach", 0))
            z = np.array([kin.tip_pose(q).translation[2] for q in traj.q_rad[n_app:]])
            low = n_app + int(np.argmin(z))
            waiter = _snapshot_at(session, keys, out / f"snapshot_tilt{int(round(run.tilt_deg))}.png",
                                  t0 + float(traj.time_to_goal_s[low]), shots)
        result = ex.wait(timeout_s)
    run.ok, run.message, run.trajectory_id = result.ok, result.message, result.trajectory_id
    if waiter is not None:
        waiter.join(timeout=15.0)
    images = [s for s in shots if s]
    if not run.ok:
        print(f"      {run.tilt_deg:>4g}°: FAILED: {run.message}", flush=True)
        return images
    t0, traj = rec.trajectories[run.trajectory_id]
    if not rec.wait_states_until(t0 + float(traj.time_to_goal_s[-1]) + SETTLE_S, timeout_s):
        run.ok, run.message = False, "no robot state arrived after the settling time"
        print(f"      {run.tilt_deg:>4g}°: FAILED: {run.message}", flush=True)
        return images
    m = measure(run, rec, kin, int(result.plan.get("n_approach", 0)))
    print(f"      {run.tilt_deg:>4g}°: done in {run.planned_s:.2f} s, tip RMS {run.rms_mm:.2f} mm, "
          f"max {run.max_mm:.2f} mm, {run.rms_deg:.2f}° RMS", flush=True)
    return images + _plots(out, run, m, rec)


def run_demo(args) -> int:
    import sys

    from curvvae import artifact
    from curvvae.latent_search import stored_tilt_latents
    from curvvae.robot.kinematics import Kinematics
    from services.model_server.config import DEFAULT_MODELS_DIR
    from services.recorder.recordings import Written
    from services.runtime.session import StartupError

    from .stack import Stack, StackError, free_offset

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    models_dir = args.models_dir or DEFAULT_MODELS_DIR
    try:
        model = artifact.load(Path(models_dir) / args.model)
    except Exception as e:
        print(f"error: cannot read model {args.model!r} in {models_dir}: {e}", file=sys.stderr)
        return 2
    table = stored_tilt_latents(model)
    tilts = sorted(table) if args.tilts is None else [float(t) for t in args.tilts]
    if not tilts:
        print(f"error: model {args.model!r} stores no tilt latents; run `curvvae latent-search "
              f"{Path(models_dir) / args.model} --tilt 30 45 --store`", file=sys.stderr)
        return 2
    missing = [t for t in tilts if t not in table]
    if missing:
        print(f"error: model {args.model!r} stores no latents for {missing} degrees; run "
              f"`curvvae latent-search {Path(models_dir) / args.model} --tilt {' '.join(map(str, missing))} --store`",
              file=sys.stderr)
        return 2

    t_begin = time.monotonic()
    offset = free_offset()
    stack = Stack(port_offset=offset, metrics_base_port=0, log_dir=out / "logs", log_level="info",
                  args={"model_server": ["--models-dir", str(models_dir)],
                        "planner": ["--model", args.model]}, recordings_dir=out / "recordings")
    runs: list[Run] = []
    images: list[Path] = []
    kin = Kinematics()
    try:
        stack.start()
        print(f"[1/3] starting the system (private ports, offset {offset}; logs in {out / 'logs'})", flush=True)
        with stack.session("demo") as session:
            stack.wait_ready(session, args.timeout)
            rec = Recorder(session, stack.keys)
            written = Written(session, stack.keys)
            try:
                time.sleep(0.5)  # first robot states reach the planner
                snap = _snapshot(session, stack.keys, out / "snapshot_start.png")
                images += [snap] if snap else []
                print(f"[2/3] executing {len(tilts)} learned strategies with model {args.model!r}", flush=True)
                for tilt in tilts:
                    run = Run(float(tilt), table[float(tilt)].tolist())
                    runs.append(run)
                    images += _execute(session, stack.keys, rec, kin, out, run, args.timeout)
                for run in runs:  # the recorder finishes a file once the hold after the motion has ended
                    run.recording = written.wait(f"demo-tilt{int(round(run.tilt_deg))}", 60.0)
            finally:
                written.close()
                rec.close()
    except (StackError, StartupError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        codes = stack.stop()
    print(f"[3/3] stopped the system ({', '.join(f'{n} {c}' for n, c in codes.items())})")
    _print_table(runs)
    summary = {"runs": [dataclasses.asdict(r) | {"meets_goals": r.meets_goals()} for r in runs], "goals": GOALS,
               "images": [str(p) for p in images], "seconds": time.monotonic() - t_begin,
               "ok": all(r.ok for r in runs)}
    (out / "demo.json").write_text(json.dumps(summary, indent=2, default=float))
    print(f"plots and snapshots in {out}: {', '.join(p.name for p in images)}")
    recorded = [Path(r.recording).name for r in runs if r.recording]
    print(f"recordings (one MCAP file per execution; curvvae recordings show FILE) in {out / 'recordings'}: "
          f"{', '.join(recorded) or 'none'}")
    if args.json:
        print(json.dumps(summary, default=float))
    return 0 if summary["ok"] else 1


def _print_table(runs: list[Run]) -> None:
    print(f"{'tilt':>6} {'latent':>22} {'planned s':>9} {'tip RMS mm':>10} {'max mm':>7} {'RMS deg':>8} "
          f"{'max deg':>8} {'final mm':>9}  result")
    for r in runs:
        lat = "[" + ", ".join(f"{v:.2f}" for v in r.latent) + "]"
        verdict = ("meets goals" if r.meets_goals() else "executed, misses a goal") if r.ok else f"FAILED ({r.message})"
        print(f"{r.tilt_deg:>5g}° {lat:>22} {r.planned_s:>9.2f} {r.rms_mm:>10.2f} {r.max_mm:>7.2f} {r.rms_deg:>8.2f} "
              f"{r.max_deg:>8.2f} {r.final_mm:>9.2f}  {verdict}")
    print(f"goals (free-running): RMS <= {GOALS['rms_mm']} mm, max <= {GOALS['max_mm']} mm, orientation RMS <= "
          f"{GOALS['rms_deg']} deg, final <= {GOALS['final_mm']} mm")
