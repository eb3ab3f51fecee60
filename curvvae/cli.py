"""The library's commands of the `curvvae` command line: data, train, evaluate, the pipeline, figures and analyses.

  curvvae data synth OUT_DIR [--subjects 12 --seed N]
  curvvae data clean RAW_DIR -o clean.npz
  curvvae train --data clean.npz --model curvvae|betavae|pca [...] -o ARTIFACT_DIR
  curvvae evaluate ARTIFACT --data clean.npz
  curvvae pipeline [--out runs/pipeline]        synthesise -> clean -> train -> evaluate
  curvvae plot latents ARTIFACT [--out PNG]      Fig. 5: the fork's start pose as each latent is swept
  curvvae plot tilts ARTIFACT... [--out PNG]     how far out of its distribution each start tilt lies; tilt maps
  curvvae analyse latents ARTIFACT... [--data clean.npz [--truth truth.json]]
                                                 rotation axis/angle per latent; latent/style correlations
  curvvae analyse motions ARTIFACT...            spans, heights, path, tilt, rotation of typical motions
  curvvae analyse fork ARTIFACT                  what its start poses say about the fork frame
  curvvae latent-search ARTIFACT --tilt 30 45 60 [--store]
                                                 latents whose start pose tilts the tines that far
  curvvae sweep --data clean.npz [--paper]       Fig. 4: beta-VAE vs CurvVAE vs PCA on the pose data
  curvvae import authors CHECKPOINT -o ARTIFACT_DIR
                                                 the paper authors' CurvVAE state dict as an artifact

Every command accepts --json and then prints a one-line JSON summary last.
Bad input exits 2 with `error: <what was wrong>` on stderr and no traceback;
nothing is written unless the whole step succeeded (an output file whose
folder does not exist is refused before any work). `latent-search` exits 1
when a target tilt cannot be reached (the others are still reported), and
warns of one reached only beyond the distance the planner executes; with
--store it then stores nothing and exits 1.

The `curvvae` program is composed in services/system/cli.py, which registers
these commands (`add_library_commands`) beside the robot system's; the library
never imports the services.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from curvvae import EXIT_USAGE, artifact
from curvvae.artifact import ArtifactError
from curvvae.data.cli import add_data_commands, output_file
from curvvae.data.demos import DataError, DemoSet
from curvvae.data.synth import SynthConfig
from curvvae.evaluate import POSE_TRAIN_POINTS, TEST_FRACTION, Split, evaluate
from curvvae.fit import fit, save_fit
from curvvae.models.vae import VAEConfig
from curvvae.sweep_cli import add_sweep_command
from curvvae.train import TrainConfig

EXIT_UNREACHED = 1  # latent-search: a target tilt the model cannot reach (--store: none the planner executes)
USER_ERRORS = (DataError, ArtifactError, ValueError, OSError, FloatingPointError)
DETERMINISTIC_HELP = "the same weights bit for bit on every CPU and any number of cores (slower; docs/reproduction.md)"


def _error(e: BaseException) -> int:
    print(f"error: {e}", file=sys.stderr)
    return EXIT_USAGE


def _hidden(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"hidden widths must be integers like 1000 or 500,500, got {text!r}")
    if not widths or min(widths) < 1:
        raise argparse.ArgumentTypeError(f"hidden widths must be >= 1, got {text!r}")
    return widths


def _sci(x: float) -> str:
    """A weight as the paper writes it: 1e-3, not 0.001."""
    mantissa, exponent = f"{x:e}".split("e")
    return f"{float(mantissa):g}e{int(exponent)}"


def _add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--setting", choices=("trajectory", "pose"), default="trajectory",
                   help="trajectory model g(z, t) (default) or the pose model of Fig. 4")
    p.add_argument("--beta", type=float, default=None, help=f"KL weight (default {_sci(VAEConfig.beta)})")
    p.add_argument("--gamma", type=float, default=None,
                   help=f"curvature weight, curvvae only (default {_sci(VAEConfig.gamma)})")
    p.add_argument("--latent-dim", type=int, default=VAEConfig.latent_dim)
    p.add_argument("--hidden", type=_hidden, default=VAEConfig.hidden, help="hidden widths, e.g. 1000 or 500,500")
    p.add_argument("--batches", type=int, default=TrainConfig.batches)
    p.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-fraction", type=float, default=TEST_FRACTION,
                   help="trajectory setting: share of demonstrations held out for testing")
    p.add_argument("--train-points", type=int, default=POSE_TRAIN_POINTS,
                   help="pose setting: poses drawn for training")
    p.add_argument("--fused", choices=("auto", "on", "off"), default=TrainConfig.fused,
                   help="fused C training kernels (auto: for the one-hidden-layer VAEs they run; off: autograd)")
    p.add_argument("--deterministic", action="store_true", help=DETERMINISTIC_HELP)


def add_library_commands(sub) -> None:
    """Register the library's commands on the `curvvae` parser's subcommands (`sub`)."""
    add_data_commands(sub)

    tr = sub.add_parser("train", help="train a CurvVAE, beta-VAE or PCA model into an artifact folder")
    tr.add_argument("--data", type=Path, required=True, help="clean demonstrations (.npz from `data clean`)")
    tr.add_argument("--model", choices=("curvvae", "betavae", "pca"), required=True)
    _add_model_args(tr)
    tr.add_argument("-o", "--output", type=Path, required=True, help="artifact folder to write")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.add_argument("--json", action="store_true")
    tr.set_defaults(func=run_train)

    ev = sub.add_parser("evaluate", help="train/test RMSE of an artifact (normalised units, noiseless embedding)")
    ev.add_argument("artifact", type=Path)
    ev.add_argument("--data", type=Path, required=True)
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=run_evaluate)

    pl = sub.add_parser("pipeline", help="synthesise -> clean -> train curvvae, betavae, pca -> evaluate")
    pl.add_argument("--out", type=Path, default=Path("runs/pipeline"))
    pl.add_argument("--subjects", type=int, default=SynthConfig.subjects)
    pl.add_argument("--data-seed", type=int, default=0)
    pl.add_argument("--batches", type=int, default=TrainConfig.batches)
    pl.add_argument("--seed", type=int, default=0)
    pl.add_argument("--deterministic", action="store_true", help=DETERMINISTIC_HELP)
    pl.add_argument("--quiet", action="store_true")
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(func=run_pipeline)
    _add_latent_commands(sub)
    add_sweep_command(sub)
    _add_import_commands(sub)


def _add_latent_commands(sub) -> None:
    """plot latents, analyse latents, latent-search: what the latents mean, and which one to execute."""
    plot = sub.add_parser("plot", help="figures of an artifact").add_subparsers(dest="figure", required=True)
    pl = plot.add_parser("latents", help="Fig. 5: the fork's start pose as each latent is swept (PNG)")
    pl.add_argument("artifact", type=Path)
    pl.add_argument("--out", type=Path, default=None, help="PNG to write (default latents_<family>.png)")
    pl.add_argument("--range", type=float, default=3.0, dest="latent_range",
                    help="sweep each latent over its training mean +- this many latent units (default 3)")
    pl.add_argument("--steps", type=int, default=7, help="forks per panel (default 7)")
    pl.add_argument("--delta", type=float, default=1.0, help="half-width for the rotation in the titles")
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(func=run_plot_latents)
    pt = plot.add_parser("tilts", help="the start tilts models cover: how far out of each model's distribution "
                                       "each tilt lies, and tilt maps of the first model (PNG)")
    pt.add_argument("artifacts", type=Path, nargs="+", help="one or more artifacts (the maps show the first)")
    pt.add_argument("--out", type=Path, default=None, help="PNG to write (default tilts_<first folder>.png)")
    pt.add_argument("--tilts", type=float, nargs="+", default=list(range(20, 71, 5)), metavar="DEG",
                    help="target start tilts (default 20 25 ... 70)")
    pt.add_argument("--bound", type=float, default=6.0, help="search |z_i| <= bound (default 6)")
    pt.add_argument("--json", action="store_true")
    pt.set_defaults(func=run_plot_tilts)

    analyse = sub.add_parser("analyse", help="numbers about an artifact").add_subparsers(dest="what", required=True)
    an = analyse.add_parser("latents", help="per latent: the start-pose rotation it makes; with --data: "
                                            "correlation of latents with the true synthetic styles")
    an.add_argument("artifacts", type=Path, nargs="+", help="one or more artifacts, compared side by side")
    an.add_argument("--data", type=Path, default=None, help="clean demonstrations (.npz) for the correlations")
    an.add_argument("--truth", type=Path, default=None,
                    help="the synthetic raw set's truth.json, or the raw folder holding it "
                         "(default: the styles cleaning stored in --data)")
    an.add_argument("--delta", type=float, default=1.0,
                    help="rotation between the training mean -+ delta along each latent (default 1)")
    an.add_argument("--json", action="store_true")
    an.set_defaults(func=run_analyse_latents)
    am = analyse.add_parser("motions", help="what typical decoded motions look like (spans, heights, path, tilt, "
                                            "rotation), models side by side, each against the first")
    am.add_argument("artifacts", type=Path, nargs="+", help="trajectory models; the first is the reference")
    am.add_argument("--samples", type=int, default=300, help="latents drawn from each model's latent Gaussian")
    am.add_argument("--json", action="store_true")
    am.set_defaults(func=run_analyse_motions)
    af = analyse.add_parser("fork", help="what a model's start poses say about the fork frame: centre line, tines, "
                                         "the authors' start angle, which axis is held level")
    af.add_argument("artifact", type=Path)
    af.add_argument("--samples", type=int, default=300, help="latents drawn from the model's latent Gaussian")
    af.add_argument("--json", action="store_true")
    af.set_defaults(func=run_analyse_fork)

    ls = sub.add_parser("latent-search", help="latents whose start pose puts the tines T degrees off vertical "
                                              "(same approach direction, prongs level)")
    ls.add_argument("artifact", type=Path, nargs="?", help="artifact folder (or --model: a served model)")
    ls.add_argument("--tilt", type=float, nargs="+", required=True, metavar="DEG", help="target tilts, degrees")
    from curvvae.latent_search import SearchConfig  # its defaults are the flags' (and the wire's)

    d = SearchConfig()
    ls.add_argument("--tilt-tol", type=float, default=d.tilt_tol_deg,
                    help=f"allowed tilt error, degrees (default {d.tilt_tol_deg:g})")
    ls.add_argument("--azimuth-tol", type=float, default=d.azimuth_tol_deg,
                    help="allowed change of approach direction from the reference, degrees "
                         f"(default {d.azimuth_tol_deg:g})")
    ls.add_argument("--level-tol", type=float, default=d.level_tol_deg,
                    help=f"allowed prong-line slope, degrees (default {d.level_tol_deg:g})")
    ls.add_argument("--bound", type=float, default=d.bound, help=f"search |z_i| <= bound (default {d.bound:g})")
    ls.add_argument("--reference", type=float, nargs="+", default=None, metavar="Z",
                    help="latent whose approach direction to keep (default: the training latents' mean)")
    ls.add_argument("--prong-axis", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                    help="fork-frame axis the tines spread along (default: the fork frame's x)")
    ls.add_argument("--store", action="store_true",
                    help="write the latents into the artifact's model.json (tilt_latents), only if all are reached")
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(func=run_latent_search)


def _add_import_commands(sub) -> None:
    """import authors: a model trained elsewhere, checked and written as an ordinary artifact."""
    from curvvae import importers

    imp = sub.add_parser("import", help="models trained elsewhere, as artifacts").add_subparsers(
        dest="source", required=True)
    au = imp.add_parser("authors", help="the paper authors' CurvVAE state dict (model_state_dict.pt of "
                                        f"{importers.AUTHORS_REPOSITORY}); read weights-only, never unpickled")
    au.add_argument("checkpoint", type=Path, help="the authors' model_state_dict.pt: download "
                    f"{importers.AUTHORS_PATH} from https://github.com/{importers.AUTHORS_REPOSITORY} (branch "
                    f"{importers.AUTHORS_BRANCH}, commit {importers.AUTHORS_COMMIT[:12]}) with its LICENSE")
    au.add_argument("-o", "--output", type=Path, required=True, help="artifact folder to write")
    au.add_argument("--license", type=Path, default=None, dest="licence",
                    help="the source repository's licence text, copied into the artifact "
                         "(default: LICENSE.txt next to the checkpoint)")
    au.add_argument("--repository", default=importers.AUTHORS_REPOSITORY, help="source repository (owner/name)")
    au.add_argument("--branch", default=importers.AUTHORS_BRANCH, help="its branch")
    au.add_argument("--commit", default=importers.AUTHORS_COMMIT, help="the commit the checkpoint is from")
    au.add_argument("--path-in-repo", default=importers.AUTHORS_PATH, help="the checkpoint's path in the repository")
    au.add_argument("--json", action="store_true")
    au.set_defaults(func=run_import_authors)


def _train_config(args) -> TrainConfig:
    return TrainConfig(batches=args.batches, batch_size=args.batch_size, lr=args.lr, seed=args.seed, fused=args.fused,
                       deterministic=args.deterministic)


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.4f}"


def run_train(args) -> int:
    try:
        demos = DemoSet.load(args.data)
        tc = _train_config(args)
        result = fit(demos, args.model, args.setting, latent_dim=args.latent_dim, beta=args.beta, gamma=args.gamma,
                     hidden=args.hidden, train=tc, test_fraction=args.test_fraction,
                     train_points=args.train_points, progress=not args.quiet)
        path = save_fit(result, demos, args.output, tc, data_path=str(args.data))
    except USER_ERRORS as e:
        return _error(e)
    m = result.metrics
    speed = f", {1000 * result.seconds / tc.batches:.2f} ms/batch" if args.model != "pca" else ""
    print(f"trained {args.model} ({args.setting}) in {result.seconds:.1f} s{speed}"
          f"{' [fused kernels]' if result.fused else ''}")
    print(f"train RMSE {_fmt(m['train_rmse'])}  test RMSE {_fmt(m['test_rmse'])}  (normalised units)")
    print(f"wrote {path}")
    if args.json:
        print(json.dumps({"artifact": str(path), "family": args.model, "setting": args.setting,
                          "train_rmse": m["train_rmse"], "test_rmse": m["test_rmse"],
                          "seconds": result.seconds, "fused": result.fused}))
    return 0


def run_evaluate(args) -> int:
    try:
        model = artifact.load(args.artifact)
        demos = DemoSet.load(args.data)
        same = model.meta.get("data", {}).get("fingerprint") == demos.fingerprint()
        split = Split.from_dict(model.meta["split"]) if same else None
        m = evaluate(model, demos, split)
    except USER_ERRORS as e:
        return _error(e)
    if not same:
        print("note: this is not the data the model was trained on; all of it is treated as test data")
    print(f"{model.family} ({'trajectory' if model.is_trajectory_model else 'pose'}): "
          f"train RMSE {_fmt(m['train_rmse'])} ({m['n_train']})  test RMSE {_fmt(m['test_rmse'])} ({m['n_test']})")
    if args.json:
        print(json.dumps({"artifact": str(args.artifact), "family": model.family, "same_data": same, **m}))
    return 0


def run_pipeline(args) -> int:
    """Synthesise, clean, train the three families and evaluate them: the library's work end to end."""
    from curvvae.data.clean import CleaningConfig, clean_dataset
    from curvvae.data.synth import synthesize

    out: Path = args.out
    t0 = time.perf_counter()
    try:
        raw = out / "raw"
        print(f"[1/4] synthesising {args.subjects} subjects into {raw}")
        summary = synthesize(raw, subjects=args.subjects, seed=args.data_seed)
        print(f"      {summary['recordings']} recordings, {summary['attempts']} attempts")
        print("[2/4] cleaning")
        cleaned = clean_dataset(raw, CleaningConfig())
        data_path = out / "clean.npz"
        cleaned.demos.save(data_path)
        print("      " + cleaned.summary_line())
        if cleaned.precision is not None:
            print(f"      kept attempts vs truth: precision {cleaned.precision:.3f}, recall {cleaned.recall:.3f}")
        demos = cleaned.demos
        rows = []
        for i, family in enumerate(("curvvae", "betavae", "pca")):
            print(f"[3/4] training {family} ({i + 1}/3)")
            tc = TrainConfig(batches=args.batches, seed=args.seed, deterministic=args.deterministic)
            result = fit(demos, family, "trajectory", train=tc, progress=not args.quiet)
            path = save_fit(result, demos, out / "models" / family, tc, data_path=str(data_path))
            rows.append((family, result, path))
    except USER_ERRORS as e:
        return _error(e)
    from curvvae.plots import pipeline_summary

    figure = pipeline_summary(demos, {f: (r.model, r.metrics, r.curve) for f, r, _ in rows}, out / "summary.png")
    print("[4/4] evaluation (normalised units, noiseless embedding; trajectory setting)")
    print(f"      {'model':<9}{'train RMSE':>12}{'test RMSE':>12}{'train s':>9}  artifact")
    for family, r, path in rows:
        print(f"      {family:<9}{_fmt(r.metrics['train_rmse']):>12}{_fmt(r.metrics['test_rmse']):>12}"
              f"{r.seconds:>9.1f}  {path}")
    seconds = time.perf_counter() - t0
    print(f"done in {seconds:.0f} s; figure: {figure}; loss curves: {out}/models/*/loss_curve.png")
    if args.json:
        print(json.dumps({
            "funnel": {s["step"]: s["count"] for s in cleaned.funnel},
            "precision": cleaned.precision, "recall": cleaned.recall,
            "models": {f: {"train_rmse": r.metrics["train_rmse"], "test_rmse": r.metrics["test_rmse"],
                           "seconds": r.seconds, "artifact": str(p)} for f, r, p in rows},
            "figure": str(figure), "seconds": seconds}))
    return 0


def run_plot_latents(args) -> int:
    from curvvae.interpret import latent_rotations
    from curvvae.plots import latent_sweep

    try:
        output_file(args.out)
        model = artifact.load(args.artifact)
        out = args.out or Path(f"latents_{model.family}.png")
        rotations = latent_rotations(model, args.delta)
        path = latent_sweep(model, out, args.latent_range, args.steps, rotations)
    except USER_ERRORS as e:
        return _error(e)
    print(f"wrote {path}")
    if args.json:
        print(json.dumps({"artifact": str(args.artifact), "figure": str(path), "range": args.latent_range,
                          "rotations": [r.to_dict() for r in rotations]}))
    return 0


def run_plot_tilts(args) -> int:
    from curvvae.interpret import tilt_reach
    from curvvae.plots import tilt_coverage

    try:
        output_file(args.out)
        models = {p.name: artifact.load(p) for p in args.artifacts}
        reach = {name: tilt_reach(m, args.tilts, args.bound) for name, m in models.items()}
        out = args.out or Path(f"tilts_{args.artifacts[0].name}.png")
        path = tilt_coverage(models, reach, out)
    except USER_ERRORS as e:
        return _error(e)
    print(f"Mahalanobis distance of the latent found for each start tilt with the paper's criteria, |z_i| <= "
          f"{args.bound:g} (*: outside |z_i| <= 3; -: not reached):")
    print(f"  {'model':<16}" + "".join(f"{format(t, 'g') + '°':>8}" for t in args.tilts))
    for name, results in reach.items():
        cells = [("-" if not r.reached else f"{r.mahalanobis:.2f}" + ("*" if max(map(abs, r.latent)) > 3 else ""))
                 for r in results]
        print(f"  {name:<16}" + "".join(f"{c:>8}" for c in cells))
    print(f"wrote {path}")
    if args.json:
        print(json.dumps({"figure": str(path), "bound": args.bound,
                          "tilts": {n: [r.to_dict() for r in rs] for n, rs in reach.items()}}))
    return 0


def run_analyse_motions(args) -> int:
    from curvvae.interpret import motion_stats

    try:
        stats = {str(p): motion_stats(artifact.load(p), args.samples) for p in args.artifacts}
    except USER_ERRORS as e:
        return _error(e)
    names = list(stats)
    print(f"median [5th, 95th percentile] over {args.samples} latents drawn from each model's latent Gaussian; "
          f"ratio: median over {names[0]}'s")
    print(f"  {'':<16}" + "".join(f"{Path(n).name[:24]:>26}{'ratio' if k else '':>7}" for k, n in enumerate(names)))
    for key in stats[names[0]]:
        ref = stats[names[0]][key]["p50"]
        cells = []
        for k, n in enumerate(names):
            s = stats[n][key]
            cells.append(f"{s['p50']:>8.1f} [{s['p5']:>6.1f}, {s['p95']:>6.1f}]"
                         + (f"{s['p50'] / ref:>7.2f}" if k and ref else " " * 7 * bool(k)))
        print(f"  {key:<16}" + "".join(f"{c:>26}" if k == 0 else c for k, c in enumerate(cells)))
    if args.json:
        print(json.dumps({"samples": args.samples, "stats": stats}))
    return 0


def run_analyse_fork(args) -> int:
    from curvvae.interpret import fork_frame_evidence

    try:
        ev = fork_frame_evidence(artifact.load(args.artifact), args.samples)
    except USER_ERRORS as e:
        return _error(e)
    rows = (("centre_line_deg", "centre line (fork z) off vertical"),
            ("tine_tilt_deg", "tines off vertical (the tilt)"),
            ("authors_angle_deg", "the authors' start angle"),
            ("authors_minus_tilt_deg", "authors' angle - tilt"),
            ("x_elevation_deg", "|elevation| of fork x (prong line)"),
            ("y_elevation_deg", "|elevation| of fork y"))
    print(f"{args.artifact}: start poses of {ev['samples']} latents from its latent Gaussian, "
          f"5th / 50th / 95th percentile (deg)")
    for key, what in rows:
        print(f"  {what:<38}" + "".join(f"{v:>8.1f}" for v in ev[key]))
    print(f"  the axis across the tines held most level: {ev['level_axis_from_x_deg']:+.1f}° from fork x")
    if args.json:
        print(json.dumps(ev))
    return 0


def run_analyse_latents(args) -> int:
    """Per artifact the rotation of each latent; with --data the latent/style correlation tables side by side."""
    from curvvae.data.clean import TRUTH_FILE
    from curvvae.interpret import STYLE_FACTORS, STYLE_MEANINGS, demo_styles, latent_rotations, style_correlation

    if args.truth is not None and args.data is None:
        return _error("--truth needs --data (the demonstrations whose styles it holds)")
    try:
        models = [(str(p), artifact.load(p)) for p in args.artifacts]
        rotations = {name: latent_rotations(m, args.delta) for name, m in models}
        tables = {}
        if args.data is not None:
            demos = DemoSet.load(args.data)
            truth = None
            if args.truth is not None:
                truth_path = args.truth / TRUTH_FILE if args.truth.is_dir() else args.truth
                try:
                    truth = json.loads(truth_path.read_text())
                except json.JSONDecodeError as e:
                    raise DataError(f"{truth_path}: not valid JSON ({e})") from None
            styles = demo_styles(demos, truth)
            tables = {name: style_correlation(m, demos, styles) for name, m in models}
    except USER_ERRORS as e:
        return _error(e)
    for name, m in models:
        print(f"{name} ({m.family}): start-pose rotation from the training mean -{args.delta:g} to +{args.delta:g}")
        print(f"  {'latent':<7}{'angle':>7}  {'axis (world x, y, z)':<24}{'nearest':<15}{'off':>5}"
              f"{'tilt':>14}{'azimuth':>16}{'prong line':>16}")
        for r in rotations[name]:
            axis = " ".join(f"{v:+.2f}" for v in r.axis)
            print(f"  z{r.latent + 1:<6}{r.angle_deg:>6.1f}°  [{axis}]{'':<6}{r.nearest_axis:<15}{r.off_axis_deg:>4.0f}°"
                  f"{r.tilt_deg[0]:>7.1f}→{r.tilt_deg[1]:<5.1f}{r.azimuth_deg[0]:>+8.1f}→{r.azimuth_deg[1]:<+6.1f}"
                  f"{r.prong_line_deg[0]:>+8.1f}→{r.prong_line_deg[1]:<+6.1f}")
    if tables:
        print("correlation (Pearson r) of each latent with the generator's true style factors, noiseless embedding of "
              "the training demonstrations:")
        for f in STYLE_FACTORS:
            print(f"  {f}: {STYLE_MEANINGS[f]}")
        width = 7 * len(STYLE_FACTORS) + 3
        names = [name for name, _ in models]
        heads = [f"{m.family} ({tables[n].which} {tables[n].n})" for n, m in models]
        print("        " + "".join(f"{h[:width - 1]:<{width}}" for h in heads))
        print("        " + "".join("".join(f"{f:>7}" for f in STYLE_FACTORS) + "   " for _ in names))
        for i in range(max(m.latent_dim for _, m in models)):
            cells = []
            for n, m in models:
                row = tables[n].corr[i] if i < m.latent_dim else None
                cells.append("".join(f"{v:>+7.2f}" for v in row) + "   " if row else " " * width)
            print(f"  z{i + 1:<5}" + "".join(cells))
        print("  R²    " + "".join("".join(f"{v:>7.3f}" for v in tables[n].r2) + "   " for n in names)
              + " (each factor regressed on all latents)")
    if args.json:
        print(json.dumps({"models": [{"artifact": name, "family": m.family,
                                      "rotations": [r.to_dict() for r in rotations[name]],
                                      "correlation": tables[name].to_dict() if name in tables else None}
                                     for name, m in models], "delta": args.delta}))
    return 0


def run_latent_search(args) -> int:
    from curvvae import latent_search
    from curvvae.latent_search import LatentSearchError, SearchConfig, search_tilts

    if getattr(args, "model", None) is not None:  # the system's command line asks a running model server
        if args.artifact is not None:
            return _error("give an ARTIFACT folder or a served --model, not both")
        return args.served(args)
    if args.artifact is None:
        return _error("give the ARTIFACT folder to search (or, with the robot system, a served --model)")
    try:
        model = artifact.load(args.artifact)
        cfg = SearchConfig(tilt_tol_deg=args.tilt_tol, azimuth_tol_deg=args.azimuth_tol, level_tol_deg=args.level_tol,
                           bound=args.bound, reference_latent=tuple(args.reference) if args.reference else None,
                           prong_axis_fork=tuple(args.prong_axis) if args.prong_axis else None)
        result = search_tilts(model, args.tilt, cfg)
    except (LatentSearchError, *USER_ERRORS) as e:
        return _error(e)
    axis = " ".join(f"{v:+.3f}" for v in result.prong_axis_fork)
    print(f"{model.family}: reference latent {[round(v, 3) for v in result.reference_latent]} approaches from "
          f"azimuth {result.reference_azimuth_deg:+.1f}°; prong line along fork-frame [{axis}]; "
          f"box |z_i| <= {cfg.bound:g}; {result.seconds:.2f} s")
    print(f"  {'target':>7}{'tilt':>9}{'error':>8}{'azimuth err':>13}{'prong line':>12}{'Mahalanobis':>13}  latent")
    for r in result.results:
        latent = "(" + ", ".join(f"{v:+.3f}" for v in r.latent) + ")"
        mark = "" if r.executable else "  NOT REACHED" if not r.reached else "  BEYOND THE PLANNER'S LIMIT"
        print(f"  {r.target_tilt_deg:>6g}°{r.tilt_deg:>8.2f}°{r.tilt_error_deg:>+8.2f}°{r.azimuth_error_deg:>+12.2f}°"
              f"{r.prong_line_deg:>+11.2f}°{r.mahalanobis:>13.2f}  {latent}{mark}")
    stored = False
    code = 0
    if result.all_executable and args.store:
        try:
            latent_search.store(args.artifact, result)
        except (LatentSearchError, *USER_ERRORS) as e:
            return _error(e)
        stored = True
        print(f"stored tilt_latents {sorted(latent_search.tilt_key(t) for t in args.tilt)} in "
              f"{args.artifact}/{artifact.META}")
    for r in result.results:
        if r.warning and not args.store:
            print(f"warning: {r.warning}", file=sys.stderr)
        elif not r.executable:  # not reached, or --store and the planner would refuse it
            print(f"error: {r.note or r.warning}" + (" (nothing stored)" if args.store else ""), file=sys.stderr)
            code = EXIT_UNREACHED
    if args.json:
        print(json.dumps({"artifact": str(args.artifact), **result.to_dict(), "stored": stored}))
    return code


def run_import_authors(args) -> int:
    from curvvae import importers

    source = importers.Source(repository=args.repository, branch=args.branch, commit=args.commit,
                              path=args.path_in_repo)
    try:
        result = importers.import_authors(args.checkpoint, args.output, source=source, licence=args.licence)
    except (importers.CheckpointError, *USER_ERRORS) as e:
        return _error(e)
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    check = {True: "the published checkpoint's", False: "NOT the published checkpoint's",
             None: "nothing published to compare with"}[result.matches_published]
    print(f"imported {args.checkpoint} (sha256 {result.sha256[:12]}…, {check}) from {source.repository}"
          f"@{source.commit[:12]}; latent statistics: the prior N(0, I)")
    print(f"wrote {result.path}")
    if args.json:
        print(json.dumps({"artifact": str(result.path), "sha256": result.sha256,
                          "published_sha256": result.published_sha256, "matches_published": result.matches_published,
                          "warnings": result.warnings}))
    return 0
