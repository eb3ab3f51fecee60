"""`curvvae recordings list|show` and `curvvae replay`: the recorder's files read back, and re-executed.

    curvvae recordings list [--directory DIR]      # when, model, latent, outcome, tracking figures
    curvvae recordings show FILE [--out DIR]       # the same figures and the demo's plots, from the file alone
    curvvae replay FILE [--tolerance-mm 0.5]       # send the recorded command again and compare
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from curvvae import EXIT_USAGE
from services.runtime.client import add_client_arguments, client_settings, unanswered
from services.runtime.config import ConfigError
from services.trials.runner import RunConfig  # a replay is allowed what a trial's execution is

from .config import RecorderSettings
from .recordings import TIP_TOLERANCE_MM


def add_recordings_commands(sub) -> None:
    default_dir = RecorderSettings().directory
    rec = sub.add_parser("recordings", help="the recorder's MCAP files: list them, or show one's figures and plots")
    rsub = rec.add_subparsers(dest="recordings_command", required=True)
    ls = rsub.add_parser("list", help="every recording in a folder: when, model, latent, outcome, tracking figures")
    ls.add_argument("--directory", type=Path, default=default_dir, help=f"the recorder's folder (default {default_dir})")
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(func=run_list)
    show = rsub.add_parser("show", help="one recording's figures and the demo's plots, from the file alone")
    show.add_argument("file", type=Path)
    show.add_argument("--out", type=Path, default=None, help="folder for the plots (default: beside the file)")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=run_show)

    rp = sub.add_parser("replay", help="send a recording's command again (as `curvvae send --wait` does) and compare "
                                       "the new execution with the recorded one")
    rp.add_argument("file", type=Path)
    rp.add_argument("--tolerance-mm", type=float, default=TIP_TOLERANCE_MM,
                    help=f"executed fork-tip paths may differ by this RMS (default {TIP_TOLERANCE_MM} mm)")
    rp.add_argument("--timeout", type=float, default=RunConfig.timeout_s, help="seconds allowed for the execution")
    rp.add_argument("--json", action="store_true", help="print a one-line JSON summary last")
    add_client_arguments(rp)
    rp.set_defaults(func=run_replay)


def _error(message: object, code: int = EXIT_USAGE) -> int:
    print(f"error: {message}", file=sys.stderr)
    return code


def run_list(args) -> int:
    from .recordings import list_rows, print_list

    if not args.directory.is_dir():
        return _error(f"no folder {str(args.directory)!r} (the recorder's --directory; `curvvae up` records into "
                      f"{RecorderSettings().directory})")
    rows = list_rows(args.directory)
    if args.json:
        print(json.dumps(rows))
    else:
        print_list(rows)
    return 0


def run_show(args) -> int:
    from .recordings import RecordingError, print_show, show

    try:
        r = show(args.file, args.out if args.out is not None else args.file.parent)
    except RecordingError as e:
        return _error(e)
    if args.json:
        print(json.dumps(r))
    else:
        print_show(r)
    return 0


def run_replay(args) -> int:
    from curvvae_proto.keys import KEYS

    from services.runtime.session import StartupError, open_session

    from .recordings import RecordingError, ReplayRefused, replay

    try:
        settings = client_settings(args, "replay", wait_s=5.0)
        with open_session(settings) as session:
            result = replay(args.file, session, KEYS, args.timeout, args.tolerance_mm)
    except ConfigError as e:
        return _error(e)
    except RecordingError as e:
        return _error(e)
    except ReplayRefused as e:
        message = str(e)
        if "no model server answered" in message or "no planner" in message:
            message = f"{message}; {unanswered('answer', settings.zenoh, 10.0)}"
        print(f"refused: {message}. Nothing was sent.", file=sys.stderr)
        if args.json:
            print(json.dumps({"ok": False, "refused": message}))
        return 1
    except StartupError as e:
        return _error(e, 1)
    if "waypoints_identical" not in result:
        print(f"failed at the {result['stage']}: {result['message']}", file=sys.stderr)
    else:
        w = result["waypoints_identical"]
        print(f"replayed {args.file.name} as {result['trajectory_id']}: {result['message']}")
        print(f"  learned waypoints  {'identical (bit for bit)' if w else 'none (a baseline)' if w is None else 'DIFFERENT'}")
        d, dt = result["plan_max_diff"], result["plan_timing_max_diff_s"]
        print(f"  plan               learned fork-tip targets: max difference {'n/a' if d is None else f'{d:.3g}'} m "
              f"(<= {result['plan_tolerance']:g}); its timing: {'n/a' if dt is None else f'{dt:.3g}'} s (from "
              "the arm's pose, reported)")
        t = result["tip_rms_diff_mm"]
        print(f"  executed tip path  RMS difference {'n/a' if t is None else f'{t:.3f}'} mm "
              f"(<= {result['tolerance_mm']:g} mm)")
        print("  " + ("the same execution" if result["ok"] else "NOT the same execution"))
    if args.json:
        print(json.dumps(result, default=float))
    return 0 if result.get("ok") else 1
