"""The `curvvae` command line: the library's commands (curvvae/cli.py) and the robot system's.

    curvvae up                      # all four services on this machine, until Ctrl-C
    curvvae send 0 -1.2 0.1 --wait  # what z_put would send, then follow the execution
    curvvae send --baseline baseline-75 --wait   # the paper's 75 degree baseline instead of a latent
    curvvae demo                    # the README's main job: the CurvVAE's 30/45/60 degree latents end to end
    curvvae demo --model banana-authors    # the authors' model of the real demonstrations: its stored tilts
    curvvae query 0 -1.2 0.1        # the model server's trajectory for one latent, summarised
    curvvae trials plan -o plan.json  # the paper's Fig. 7 experiment (services/trials): plan, run, report
    curvvae recordings list         # the recorder's MCAP files (services/recorder); `replay FILE` runs one again

`main` is the `curvvae` console script (pyproject.toml): the one place where the command line is
composed. The library registers its own commands (`curvvae.cli.add_library_commands`) and never
imports the services; nothing here runs at import time.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

from curvvae import EXIT_USAGE, __version__
from curvvae.cli import add_library_commands
from services.planner.config import PlannerSettings
from services.recorder.cli import add_recordings_commands
from services.runtime.client import PORT_OFFSET, add_client_arguments, client_settings, describe, unanswered
from services.runtime.config import ConfigError, ServiceSettings
from services.sim_robot.config import SimRobotSettings
from services.trials.cli import add_trials_command
from services.trials.runner import RunConfig

from .stack import METRICS_BASE_PORT


def add_system_commands(sub) -> None:
    up = sub.add_parser("up", help="start model server, sim robot, rt controller, planner, the latent console and the "
                                   "recorder on this machine")
    add_client_arguments(up, only=PORT_OFFSET)
    up.add_argument("--metrics-base-port", type=int, default=METRICS_BASE_PORT,
                    help="metrics on base+1..base+6 (model server, sim, controller, planner, console, recorder); 0 = "
                         "any free port")
    up.add_argument("--log-dir", type=Path, default=Path("runs/up"), help="one log file per service")
    up.add_argument("--sim-mode", choices=("free", "lockstep"), default=SimRobotSettings.mode)  # the services' own
    up.add_argument("--log-level", default=ServiceSettings.log_level, choices=("debug", "info", "warning", "error"))
    up.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for every service")
    up.add_argument("--no-console", dest="console", action="store_false",
                    help="without the latent console (the web page on 127.0.0.1:8470 + the port offset)")
    up.add_argument("--recordings", type=Path, default=None,
                    help="the recorder's folder: one MCAP file per execution (curvvae recordings list); default: "
                         "recordings beside the log folder (runs/recordings)")
    up.add_argument("--no-recorder", dest="recorder", action="store_false", help="without the recorder")
    up.add_argument("--live-port", type=int, default=0, help="the recorder serves its channels live to the "
                    "Foxglove app (WebSocket, loopback) on this port (0: off)")
    up.set_defaults(func=run_up)

    send = sub.add_parser("send", help="put a latent on fork/latent (or a baseline on fork/baseline) exactly as "
                                       "z_put would")
    send.add_argument("latent", type=float, nargs="*", help="latent values, e.g. 0 -1.2 0.1")
    send.add_argument("--baseline", default="", metavar="NAME", help="a hard-coded baseline instead of a latent: "
                      "baseline-75 or baseline-45 (the paper's; curvvae/baselines.py)")
    send.add_argument("--model", default="", help="served model name (default: the planner's)")
    timing = send.add_mutually_exclusive_group()
    timing.add_argument("--duration", type=float, default=None, help="seconds for the learned motion, or the "
                        "whole baseline (it lasts that long where the joint limits allow, else as short as they "
                        "allow)")
    timing.add_argument("--fastest", action="store_true", help="the learned motion (or the baseline) as fast as "
                        "the joint limits allow")
    send.add_argument("--id", default="", help="command id (default: a fresh one when --wait)")
    send.add_argument("--wait", action="store_true", help="follow the execution and print its result")
    send.add_argument("--timeout", type=float, default=60.0, help="seconds to wait with --wait")
    send.add_argument("--json", action="store_true", help="print a one-line JSON summary last")
    add_client_arguments(send)
    send.set_defaults(func=run_send)

    demo = sub.add_parser("demo", help="start the system, execute a model's stored tilt latents (the CurvVAE's: "
                                       "30/45/60 degrees), measure, plot, stop")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"), help="table, plots, snapshots and logs")
    demo.add_argument("--model", default=PlannerSettings.model,
                      help="served model whose stored tilt latents to execute")
    demo.add_argument("--models-dir", type=Path, default=None, help="artifact folder (default: the shipped models)")
    demo.add_argument("--tilts", type=float, nargs="+", default=None,
                      help="start tilts (deg) among the model's stored ones (default: all of them)")
    demo.add_argument("--timeout", type=float, default=RunConfig.timeout_s,
                      help="seconds allowed for start-up and each execution")
    demo.add_argument("--json", action="store_true")
    demo.set_defaults(func=run_demo)

    planner = PlannerSettings()  # a query asks what the planner would
    q = sub.add_parser("query", help="ask the running model server for the trajectory of one latent")
    q.add_argument("latent", type=float, nargs="+", help="latent values, e.g. 0 -1.2 0.1")
    q.add_argument("--model", default=planner.model, help=f"served model name (default {planner.model})")
    q.add_argument("--waypoints", type=int, default=planner.n_waypoints,
                   help=f"waypoints (default {planner.n_waypoints}, the planner's)")
    q.add_argument("--duration", type=float, default=planner.duration_s,
                   help=f"seconds (default {planner.duration_s:g}, the planner's)")
    q.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the answer")
    q.add_argument("--json", action="store_true")
    add_client_arguments(q)
    q.set_defaults(func=run_query)

    add_trials_command(sub)
    add_recordings_commands(sub)


def add_served_latent_search(ls: argparse.ArgumentParser) -> None:
    """The library's `latent-search`, extended: `--model NAME` asks a running model server instead."""
    ls.add_argument("--model", default=None, help="ask the running model server for its served model NAME "
                    "instead of reading ARTIFACT (the options below say how to reach it)")
    ls.add_argument("--timeout", type=float, default=10.0, help="with --model: seconds to wait for the answer")
    add_client_arguments(ls)
    ls.set_defaults(served=run_served_latent_search)


def run_demo(args) -> int:
    from .demo import run_demo as run

    return run(args)


def _error(message: object) -> int:
    print(f"error: {message}", file=sys.stderr)
    return EXIT_USAGE


def run_up(args) -> int:
    from services.runtime.session import StartupError

    from .stack import Stack, StackError, console_url

    try:
        offset = client_settings(args, "up", only=PORT_OFFSET).zenoh.embedded_port_offset
    except ConfigError as e:
        return _error(e)
    stack = Stack(port_offset=offset, metrics_base_port=args.metrics_base_port, log_dir=args.log_dir,
                  log_level=args.log_level, args={"sim_robot": ["--mode", args.sim_mode],
                                                  "recorder": ["--live-port", str(args.live_port)]},
                  console=args.console, recorder=args.recorder,
                  recordings_dir=args.recordings or args.log_dir.parent / "recordings")
    stopping = []
    old = {s: signal.signal(s, lambda *_: stopping.append(1)) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    try:
        stack.start()
        print(f"starting {', '.join(stack.procs)} (logs in {args.log_dir})", flush=True)
        with stack.session("up") as session:
            stack.wait_ready(session, args.timeout)
        print("all services up:")
        for name in stack.services:
            port = stack.metrics[name]
            metrics = f"http://127.0.0.1:{port}/metrics" if port else "(see its log)"
            print(f"  {name:<14} zenoh {stack.endpoint(name):<20} metrics {metrics}")
        if args.console:
            print(f"console  {console_url(http_port=stack.console_port)}   (the latent console: open it in a browser)")
        if args.recorder:
            live = f"; live in Foxglove at ws://127.0.0.1:{args.live_port}" if args.live_port else ""
            print(f"recordings  {stack.recordings_dir}   (curvvae recordings list --directory {stack.recordings_dir}"
                  f"{live})")
        flag = f" --port-offset {offset}" if offset else ""
        print(f"try: curvvae send 0 -1.2 0.1 --wait{flag}   or   z_put -e {stack.endpoint('planner')} -k "
              "fork/latent -p '[0,-1.2,0.1]'   (Ctrl-C stops everything)", flush=True)
        while not stopping:
            for name in stack.dead_optional():
                print(f"warning: {stack.death_report(name)}\nthe other services go on", file=sys.stderr)
            died = stack.dead()
            if died:
                print(f"error: {stack.death_report(died)}", file=sys.stderr)
                print("stopping everything", file=sys.stderr)
                code = 1
                break
            time.sleep(0.2)
    except (StackError, StartupError) as e:
        print(f"error: {e}", file=sys.stderr)
        code = 1
    finally:
        codes = stack.stop()
        for s, h in old.items():
            signal.signal(s, h)
    if codes:
        print("stopped: " + ", ".join(f"{n} ({c})" for n, c in codes.items()))
    return code


def run_send(args) -> int:
    from services.runtime.session import StartupError, open_session

    from curvvae_proto.keys import KEYS

    from .send import Execution, baseline_text, latent_text, new_command_id, planner_subscribed, put_latent

    if bool(args.latent) == bool(args.baseline):
        return _error("give latent values or --baseline NAME, not both" if args.latent else
                      "give latent values (e.g. 0 -1.2 0.1) or --baseline NAME")
    if args.baseline and args.model:
        return _error("--model names the model of a latent; a baseline has none")
    command_id = args.id or (new_command_id() if args.wait else "")
    if args.baseline:
        key, text = KEYS.fork_baseline, baseline_text(args.baseline, args.duration, command_id, args.fastest)
    else:
        key, text = KEYS.fork_latent, latent_text(args.latent, args.model, args.duration, command_id, args.fastest)
    try:
        settings = client_settings(args, "send", wait_s=5.0)
        with open_session(settings) as session:
            if not args.wait:
                if not planner_subscribed(session, 5.0, key=key):
                    return _failed(args, unanswered(f"planner subscribed to {key}", settings.zenoh, 5.0,
                                                    "planner") + " Nothing was put.")
                put_latent(session, text, key=key)
                print(f"put on {key}: {text}")
                if args.json:
                    print(json.dumps({"ok": True, "put": text, "command_id": command_id}))
                return 0
            with Execution(session, command_id) as ex:
                if not planner_subscribed(session, 5.0, key=key):
                    return _failed(args, unanswered(f"planner subscribed to {key}", settings.zenoh, 5.0,
                                                    "planner") + " Nothing was put.")
                ex.mark_sent()
                put_latent(session, text, key=key)
                print(f"put on {key}: {text}", flush=True)
                out = ex.wait(args.timeout)
    except ConfigError as e:
        return _error(e)
    except StartupError as e:
        return _failed(args, str(e))
    executed = (out.finished_at_s or 0) - (out.started_at_s or out.sent_at_s) if out.ok else None
    if out.ok:
        print(f"done: {out.message}; planned {out.planned_duration_s:.2f} s, executed {executed:.2f} s")
    else:
        print(f"failed at the {out.stage}: {out.message}", file=sys.stderr)
    if args.json:
        print(json.dumps({"ok": out.ok, "put": text, "command_id": command_id, "stage": out.stage,
                          "message": out.message, "trajectory_id": out.trajectory_id,
                          "planned_duration_s": out.planned_duration_s, "executed_s": executed}))
    return 0 if out.ok else 1


def _failed(args, message: str) -> int:
    """A client command that reached nothing to act on: exit 1, with the JSON summary where asked."""
    print(f"error: {message}", file=sys.stderr)
    if getattr(args, "json", False):
        print(json.dumps({"ok": False, "error": message}))
    return 1


def _ask(settings, key: str, payload: bytes, timeout_s: float):
    """The first reply to a query on `key` within `timeout_s` (peers may still be connecting), or None."""
    from services.runtime.session import open_session

    deadline = time.monotonic() + timeout_s
    with open_session(settings) as session:
        while time.monotonic() < deadline:
            for r in session.get(key, payload=payload, timeout=max(0.1, deadline - time.monotonic())):
                return r
            time.sleep(0.1)
    return None


def _ask_model_server(args, client: str, build):
    """(settings, the answer's bytes) of the model server to `build()`'s (key, request); or (settings, an exit
    code) once it has said what went wrong: a bad request or option (2), nothing reached or answered (1), a
    refusal (2)."""
    from curvvae_proto.codec import ProtoError
    from services.runtime.session import StartupError

    settings = None
    try:
        key, request = build()
        settings = client_settings(args, client, wait_s=args.timeout)
        reply = _ask(settings, key, request.encode(), args.timeout)
    except (ProtoError, ConfigError) as e:
        return settings, _error(e)
    except StartupError as e:
        return settings, _failed(args, str(e))
    if reply is None:
        return settings, _failed(args, unanswered(f"model server answered on {key}", settings.zenoh, args.timeout,
                                                  "model_server"))
    if reply.ok is None:
        return settings, _error(_refusal(reply))
    return settings, reply.ok.payload.to_bytes()


def _refusal(reply) -> str:
    from curvvae_proto.codec import ProtoError
    from curvvae_proto.messages import ErrorReply

    try:
        err = ErrorReply.decode(reply.err.payload.to_bytes())
        return f"model server refused the query ({err.code}): {err.message}"
    except ProtoError:
        return f"model server refused the query: {reply.err.payload.to_bytes()[:200]!r}"


def run_query(args) -> int:
    """`curvvae query 0 -1.2 0.1`: a summary of the served trajectory, or the server's error."""
    import numpy as np

    from curvvae_proto.keys import KEYS
    from curvvae_proto.messages import TrajectoryReply, TrajectoryRequest
    from curvvae.fork import start_tilt_deg

    settings, answer = _ask_model_server(args, "query", lambda: (
        KEYS.model_trajectory(args.model),
        TrajectoryRequest(latents=np.asarray([args.latent], dtype=np.float64), model=args.model,
                          n_waypoints=args.waypoints, duration_s=args.duration)))
    if isinstance(answer, int):
        return answer
    traj = TrajectoryReply.decode(answer)
    poses = traj.poses[0]
    pos_mm = poses[:, :3] * 1000
    length = float(np.linalg.norm(np.diff(pos_mm, axis=0), axis=1).sum())
    tilt = start_tilt_deg(poses)
    print(f"model {traj.model}: {len(traj.t_s)} waypoints over {traj.t_s[-1]:.2f} s (from {describe(settings.zenoh, 'model_server')})")
    print(f"  start  xyz {pos_mm[0].round(1).tolist()} mm, quat (w,x,y,z) {poses[0, 3:7].round(3).tolist()}")
    print(f"  end    xyz {pos_mm[-1].round(1).tolist()} mm, quat (w,x,y,z) {poses[-1, 3:7].round(3).tolist()}")
    print(f"  path length {length:.1f} mm, start tilt {tilt:.1f} deg off vertical, "
          f"Mahalanobis distance {traj.latent_mahalanobis[0]:.2f} (to the model's training latents, or to "
          "N(0, I) where its latent_stats are the prior)")
    if traj.flags[0]:
        print(f"  warning: {', '.join(traj.flags[0])}")
    if args.json:
        print(json.dumps({"model": traj.model, "waypoints": len(traj.t_s), "duration_s": float(traj.t_s[-1]),
                          "start": poses[0].tolist(), "end": poses[-1].tolist(), "path_length_mm": length,
                          "start_tilt_deg": tilt, "mahalanobis": float(traj.latent_mahalanobis[0]),
                          "flags": traj.flags[0]}))
    return 0


def run_served_latent_search(args) -> int:
    """`curvvae latent-search --model curvvae --tilt 30 45`: the running model server's search."""
    import numpy as np

    from curvvae.cli import EXIT_UNREACHED
    from curvvae_proto.keys import KEYS
    from curvvae_proto.messages import LatentSearchReply, LatentSearchRequest

    if args.store or args.prong_axis:
        return _error("--store and --prong-axis work on an ARTIFACT folder, not on a served --model")
    settings, answer = _ask_model_server(args, "latent_search", lambda: (
        KEYS.model_latent_search(args.model),
        LatentSearchRequest(tilt_deg=np.asarray(args.tilt, dtype=np.float64), model=args.model,
                            tilt_tol_deg=args.tilt_tol, azimuth_tol_deg=args.azimuth_tol,
                            level_tol_deg=args.level_tol, latent_bound=args.bound,
                            reference_latent=np.asarray(args.reference or (), dtype=np.float64))))
    if isinstance(answer, int):
        return answer
    r = LatentSearchReply.decode(answer)
    print(f"model {r.model} (served at {describe(settings.zenoh, 'model_server')}): reference azimuth "
          f"{r.reference_azimuth_deg:+.1f}°, box |z_i| <= {args.bound:g}")
    print(f"  {'target':>7}{'tilt':>9}{'azimuth err':>13}{'prong line':>12}{'Mahalanobis':>13}  latent")
    for i, target in enumerate(r.target_tilt_deg):
        latent = "(" + ", ".join(f"{v:+.3f}" for v in r.latents[i]) + ")"
        print(f"  {target:>6g}°{r.tilt_deg[i]:>8.2f}°{r.azimuth_error_deg[i]:>+12.2f}°{r.prong_line_deg[i]:>+11.2f}°"
              f"{r.latent_mahalanobis[i]:>13.2f}  {latent}{'' if r.reached[i] else '  NOT REACHED'}")
    for note in r.notes:
        if note:
            print(f"error: {note}", file=sys.stderr)
    if args.json:
        print(json.dumps({"model": r.model, "targets": [
            {"target_tilt_deg": float(t), "reached": bool(ok), "latent": r.latents[i].tolist(),
             "tilt_deg": float(r.tilt_deg[i]), "mahalanobis": float(r.latent_mahalanobis[i]), "note": r.notes[i]}
            for i, (t, ok) in enumerate(zip(r.target_tilt_deg, r.reached))]}))
    return 0 if all(r.reached) else EXIT_UNREACHED


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="curvvae", description="CurvVAE: learn fork strategies from human "
                                     "demonstrations (data, train, evaluate, figures) and execute them on the "
                                     "simulated Gen3 (up, send, demo, query).")
    parser.add_argument("--version", action="version", version=f"curvvae {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    add_library_commands(sub)
    add_system_commands(sub)
    add_served_latent_search(sub.choices["latent-search"])
    return parser


def main(argv: list[str] | None = None) -> int:
    """The `curvvae` console script (also `python -m services.system.cli`)."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
