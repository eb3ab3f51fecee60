"""`curvvae trials`: the paper's Fig. 7 experiment, planned, run on a stack, judged and reported.

    curvvae trials plan -o plan.json [--trials-per-strategy 25] [--plates paper ceramic] [--seed 0]
    curvvae trials run --plan plan.json --out runs/trials [--private-stack] [--judge sim|operator]
    curvvae trials report runs/trials [--json]

`run` copies the plan into its folder before the first trial and resumes from there when run again (the
plan may then be left out); it writes the report when it ends. Registered by services/system/cli.py;
nothing here runs at import time, and the heavy imports wait for the command that needs them.
"""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path

from curvvae import EXIT_USAGE
from services.runtime.client import add_client_arguments

from .judge import HOLD_S
from .plan import JITTER_M, PLATES, STRATEGIES, TRIALS_PER_STRATEGY
from .runner import JUDGES, SIM, RunConfig

SIM_NOTE = ("Judged by the sim: a trial succeeds when the sim's food state says the slice is on the fork "
            f"{HOLD_S:g} s after the motion ended. These rates are a property of the simulator's acquisition "
            "model (its slice, its plates' friction, its puncture and release rules), not evidence about real "
            "bananas.")
OPERATOR_NOTE = "Judged by an operator, who placed each slice and said whether it stayed on the fork."


def add_trials_command(sub) -> None:
    trials = sub.add_parser("trials", help="the paper's Fig. 7 experiment: plan, run and report banana slice "
                                           "acquisition trials")
    tsub = trials.add_subparsers(dest="trials_command", required=True)

    plan = tsub.add_parser("plan", help="write a seeded trial plan: strategies x slice blocks x plates")
    plan.add_argument("-o", "--out", type=Path, required=True, help="the plan file to write (JSON)")
    plan.add_argument("--trials-per-strategy", type=int, default=TRIALS_PER_STRATEGY,
                      help=f"trials of each strategy on each plate (default {TRIALS_PER_STRATEGY}, the paper's)")
    plan.add_argument("--plates", nargs="+", default=list(PLATES), choices=PLATES,
                      help="plates in the order they run (default: paper, then ceramic)")
    plan.add_argument("--seed", type=int, default=0, help="seeds the order within each slice block and the "
                      "blocks' placements")
    plan.add_argument("--strategies", nargs="+", default=list(STRATEGIES),
                      help="<model>-<tilt> (a stored tilt latent) or baseline-75 / baseline-45 (default: the "
                           f"paper's seven: {' '.join(STRATEGIES)})")
    plan.add_argument("--jitter-mm", type=float, default=JITTER_M * 1e3,
                      help=f"the slice lands up to this far from the plate's mark in x and y (default "
                           f"{JITTER_M * 1e3:g})")
    plan.add_argument("--models-dir", type=Path, default=None, help="where the models' artifacts are (default: "
                      "the shipped ones, what `curvvae up` serves)")
    plan.add_argument("--json", action="store_true")
    plan.set_defaults(func=run_plan)

    run = tsub.add_parser("run", help="run a plan's trials on a stack (resumes where a run stopped)")
    run.add_argument("--plan", type=Path, default=None, help="the plan (default: the one in --out, to resume)")
    run.add_argument("--out", type=Path, required=True, help="the run's folder: plan, attempts, records, report")
    run.add_argument("--judge", choices=JUDGES, default=SIM, help="sim: the sim places each slice and its food "
                     "state judges it; operator: a person places it and says what happened")
    run.add_argument("--private-stack", action="store_true", help="start a stack of its own on free ports for "
                     "the run (logs in OUT/logs), and stop it at the end")
    run.add_argument("--models-dir", type=Path, default=None, help="with --private-stack: the models to serve "
                     "(default: the shipped ones)")
    run.add_argument("--retries", type=int, default=1, help="more attempts for a trial that could not be "
                     "judged (a controller fault, say) (default 1)")
    run.add_argument("--limit", type=int, default=None, help="stop after this many attempts (the rest resumes)")
    run.add_argument("--timeout", type=float, default=RunConfig.timeout_s,
                     help="seconds allowed for one execution and for the stack to start")
    run.add_argument("--json", action="store_true", help="print the report's summary as one JSON line last")
    add_client_arguments(run)
    run.set_defaults(func=run_run)

    rep = tsub.add_parser("report", help="success rates, Fisher's tests, the paper beside the run, the figure")
    rep.add_argument("folder", type=Path, help="a run's folder (what `trials run --out` wrote)")
    rep.add_argument("--json", action="store_true")
    rep.set_defaults(func=run_report)


def _error(message: object) -> int:
    print(f"error: {message}", file=sys.stderr)
    return EXIT_USAGE


def run_plan(args) -> int:
    from services.model_server.config import DEFAULT_MODELS_DIR

    from .plan import PlanError, make_plan, resolve_strategy

    if args.out.is_dir() or not args.out.parent.is_dir():
        return _error(f"{args.out}: give a file in a folder that exists")
    try:
        models = args.models_dir or DEFAULT_MODELS_DIR
        strategies = [resolve_strategy(name, models) for name in args.strategies]
        plan = make_plan(strategies, args.plates, args.trials_per_strategy, args.seed, args.jitter_mm * 1e-3)
    except PlanError as e:
        return _error(e)
    plan.save(args.out)
    print(f"{args.out}: {len(plan.trials)} trials, {plan.trials_per_strategy} of each of {len(strategies)} "
          f"strategies on each of {len(plan.plates)} plates ({', '.join(plan.plates)}), seed {plan.seed}, "
          f"sha256 {plan.sha256[:12]}…")
    for s in strategies:
        what = (f"{s.model} latent ({', '.join(f'{v:+.3f}' for v in s.latent)}) for {s.tilt_deg:g}°, weights "
                f"{s.weights_sha256[:12]}…" if s.learned else "baseline: " + ", ".join(
                    f"{k} {v:g}" for k, v in s.baseline.items() if isinstance(v, (int, float))))
        print(f"  {s.name:<14} {what}")
    if args.json:
        print(json.dumps({"plan": str(args.out), "sha256": plan.sha256, "trials": len(plan.trials),
                          "strategies": plan.strategy_names, "plates": list(plan.plates)}))
    return 0


def _plan_for_run(args):
    """The run folder's plan: the one given, copied there first; or the one already there (a resume)."""
    from .plan import PlanError, load
    from .records import RunFolder

    run = RunFolder(args.out)
    if args.plan is None:
        if not run.plan_path.exists():
            raise PlanError(f"{args.out} holds no plan: give --plan (made by `curvvae trials plan`)")
        return load(run.plan_path), run
    plan = load(args.plan)
    if run.plan_path.exists():
        there = load(run.plan_path)
        if there.sha256 != plan.sha256:
            raise PlanError(f"{args.out} holds a run of another plan (sha256 {there.sha256[:12]}…, {args.plan} is "
                            f"{plan.sha256[:12]}…): give another --out, or leave --plan out to resume that run")
        return plan, run
    args.out.mkdir(parents=True, exist_ok=True)
    plan.save(run.plan_path)
    return plan, run


def run_run(args) -> int:
    from services.runtime.client import client_settings
    from services.runtime.config import ConfigError
    from services.runtime.session import StartupError, open_session
    from services.system.stack import StackError

    from .judge import OperatorJudge
    from .plan import PlanError
    from .records import RecordError
    from .runner import OPERATOR, Link, RunConfig, Runner, RunError

    if args.retries < 0 or (args.limit is not None and args.limit < 0):
        return _error("--retries and --limit: expected >= 0")
    try:
        plan, run = _plan_for_run(args)
        run.read_records(plan.sha256)  # refuse a folder of another plan's records before anything starts
    except (PlanError, RecordError) as e:
        return _error(e)
    config = RunConfig(judge=args.judge, retries=args.retries, timeout_s=args.timeout, limit=args.limit)
    stopping: list[int] = []

    def on_signal(signum, frame):
        if stopping:
            raise KeyboardInterrupt
        stopping.append(signum)
        print("stopping after this trial (again: stop now; the trial in progress then runs again on resume)",
              file=sys.stderr, flush=True)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    stack = None
    code = 0
    try:
        if args.private_stack:
            stack = _private_stack(args)
            session_cm = stack.session("trials")
        else:
            session_cm = open_session(client_settings(args, "trials", wait_s=5.0))
        with session_cm as session:
            if stack is not None:
                stack.wait_ready(session, args.timeout)
            link = Link(session, stack.keys if stack else _keys())
            try:
                food = operator = board = None
                if args.judge == SIM:
                    from .food import SimFood

                    food = SimFood(link)
                if args.judge == OPERATOR:
                    from .prompt import PromptBoard

                    board = PromptBoard(session, link.keys)  # the same questions in the operator's consoles
                    operator = OperatorJudge(sys.stdin, sys.stdout, board)
                result = Runner(plan, run, link, config, food=food, operator=operator,
                                say=lambda m: print(m, flush=True), stop=lambda: bool(stopping)).run()
            finally:
                if board is not None:
                    board.close()
                link.close()
        print(f"this run: {result['attempts']} attempts in {result['wall_s']:.0f} s, {result['controller_faults']} "
              f"controller faults; {result['remaining']} trials left")
    except (ConfigError, PlanError, RecordError) as e:
        code = _error(e)
    except (RunError, StackError, StartupError) as e:
        print(f"error: {e}", file=sys.stderr)
        code = 1
    except EOFError as e:
        print(f"stopped: {e}", file=sys.stderr)
        code = 1
    finally:
        if stack is not None:
            stack.stop()
        for s, h in old.items():
            signal.signal(s, h)
    summary = _report(run.folder, quiet=False)
    if args.json and summary is not None:
        print(json.dumps(_bench_keys(summary)))
    return code


def _keys():
    from curvvae_proto.keys import KEYS

    return KEYS


def _private_stack(args):
    from services.model_server.config import DEFAULT_MODELS_DIR
    from services.system.stack import Stack, free_offset

    offset = free_offset()
    stack = Stack(port_offset=offset, metrics_base_port=0, log_dir=args.out / "logs", log_level="info",
                  args={"model_server": ["--models-dir", str(args.models_dir or DEFAULT_MODELS_DIR)]},
                  recordings_dir=args.out / "recordings")  # each trial's record names its file there
    print(f"starting a private stack (port offset {offset}; logs in {args.out / 'logs'})", flush=True)
    stack.start()
    return stack


def _bench_keys(s: dict) -> dict:
    return {k: s[k] for k in ("strategies", "plates", "trials_planned", "trials_completed", "trials_judged",
                              "controller_faults", "success_rate", "wall_s_per_trial")}


def _report(folder: Path, quiet: bool) -> dict | None:
    """Summarise a run folder and write its report files; None (and an error line) where it cannot."""
    from . import report
    from .plan import PlanError, load
    from .records import RecordError, RunFolder

    run = RunFolder(folder)
    try:
        plan = load(run.plan_path)
        records = run.read_records(plan.sha256)
    except (PlanError, RecordError) as e:
        print(f"error: {e}", file=sys.stderr)
        return None
    s = report.summarise(plan, records, run.attempts.read())
    judges = s["judges"]
    note = " ".join(n for j, n in (("sim", SIM_NOTE), ("operator", OPERATOR_NOTE)) if j in judges)
    paths = report.write(folder, s, note)
    if not quiet:
        print(report.markdown(s, note), end="")
        print(f"report: {paths['markdown']}, {paths['json']}, figure {paths['figure']}")
    return s


def run_report(args) -> int:
    if not (args.folder / "plan.json").exists():
        return _error(f"{args.folder}: no plan.json there; give the folder `curvvae trials run --out` wrote")
    s = _report(args.folder, quiet=False)
    if s is None:
        return EXIT_USAGE
    if args.json:
        print(json.dumps(_bench_keys(s) | {"pairwise": s["pairwise"], "pooled": s["pooled"]}))
    return 0
