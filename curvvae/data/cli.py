"""`curvvae data ...` subcommands: synthesise raw demonstrations, clean a raw folder.

Registered on an argparse subparsers object by `add_data_commands`; each
handler takes the parsed args and returns an exit code. Data errors are
printed as `error: <message>` on stderr with exit code 2, never as a
traceback. Output files are written atomically (DemoSet.save).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from curvvae import EXIT_USAGE

from .clean import CleaningConfig, clean_dataset
from .demos import DataError
from .raw import Recording
from .synth import SynthConfig, synthesize


def output_file(path: Path | None) -> Path | None:
    """An output file's path, checked before any work: its folder must exist and it must not be one.

    The one such check of every `curvvae` command that writes a file (curvvae.cli imports it from here).
    """
    if path is None:
        return None
    if path.is_dir():
        raise DataError(f"{path}: is a folder; give the file to write in it, e.g. {path / 'figure.png'}")
    if not path.parent.is_dir():
        raise DataError(f"{path}: the output folder {path.parent} does not exist; create it first "
                        f"(mkdir -p {path.parent})")
    return path


def add_data_commands(subparsers) -> argparse.ArgumentParser:
    """Add `data synth` and `data clean` under a `data` command."""
    data = subparsers.add_parser("data", help="demonstration data: synthesise, clean")
    sub = data.add_subparsers(dest="data_command", required=True)

    synth = sub.add_parser("synth", help="write synthetic raw recordings (the real dataset's format) + truth.json")
    synth.add_argument("out_dir", type=Path)
    synth.add_argument("--subjects", type=int, default=SynthConfig.subjects)
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    synth.set_defaults(func=run_synth)

    clean = sub.add_parser("clean", help="clean raw recordings into a DemoSet (.npz)")
    clean.add_argument("raw_dir", type=Path)
    clean.add_argument("-o", "--output", type=Path, default=Path("clean.npz"))
    clean.add_argument("--food", default=Recording.food)
    clean.add_argument("--json", action="store_true", help="last line: a one-line JSON summary")
    clean.set_defaults(func=run_clean)
    return data


def _error(e: Exception) -> int:
    print(f"error: {e}", file=sys.stderr)
    return EXIT_USAGE


def run_synth(args: argparse.Namespace) -> int:
    try:
        summary = synthesize(args.out_dir, subjects=args.subjects, seed=args.seed)
    except (DataError, OSError) as e:
        return _error(e)
    print(f"wrote {summary['recordings']} recordings ({summary['attempts']} attempts, "
          f"{summary['should_survive']} should survive cleaning) to {summary['out_dir']} "
          f"in {summary['seconds']:.1f} s")
    if args.json:
        print(json.dumps(summary))
    return 0


def run_clean(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    try:
        output_file(args.output)
        result = clean_dataset(args.raw_dir, CleaningConfig(), food=args.food)
        result.demos.save(args.output)
    except (DataError, OSError) as e:
        return _error(e)
    seconds = time.perf_counter() - t0
    print(result.summary_line())
    print(f"{'step':<22}{'count':>7}{'dropped':>9}")
    for step in result.funnel:
        print(f"{step['step']:<22}{step['count']:>7}{step['dropped']:>9}")
    if result.precision is not None:
        print(f"against truth.json: precision {result.precision:.3f}, recall {result.recall:.3f}")
    print(f"wrote {len(result.demos.ids)} attempts to {args.output} ({seconds:.2f} s)")
    if args.json:
        print(json.dumps({
            "counts": {s["step"]: s["count"] for s in result.funnel},
            "precision": result.precision, "recall": result.recall,
            "seconds": seconds, "output": str(args.output),
        }))
    return 0
