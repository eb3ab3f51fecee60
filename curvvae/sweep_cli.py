"""`curvvae sweep`: the Fig. 4 sweep from the command line (curvvae.sweep does the work).

  curvvae sweep --data clean.npz [--out runs/sweep] [--paper] [--batches N --seeds N
                --betas B... --gammas G... --lrs LR... --pca-dims D...] [--json]

Without --paper the default budget runs (SweepConfig's defaults); with it the authors' full one.
Any budget flag overrides either. Rerunning with the same --out trains only the rows its CSV
lacks. Bad flags or data exit 2 with `error: ...`; nothing is trained then.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from curvvae import EXIT_USAGE
from curvvae.data.demos import DataError, DemoSet
from curvvae.sweep import CSV_NAME, FIGURE_NAME, PAPER_LRS, SUMMARY_NAME, SweepConfig, run_sweep

# flag -> SweepConfig field, for the flags that override the budget (None: not given)
_OVERRIDES = ("batches", "seeds", "betas", "gammas", "lrs", "pca_dims", "curvvae_beta", "curv_step",
              "train_points", "split_seed", "units", "trainer", "device", "group_size", "workers")


def add_sweep_command(subparsers) -> argparse.ArgumentParser:
    d = SweepConfig()
    sw = subparsers.add_parser("sweep", help="Fig. 4: beta-VAE vs CurvVAE vs PCA on the pose data (CSV, PNG, summary)")
    sw.add_argument("--data", type=Path, required=True, help="clean demonstrations (.npz from `data clean`)")
    sw.add_argument("--out", type=Path, default=Path("runs/sweep"), help="output folder (default runs/sweep)")
    sw.add_argument("--paper", action="store_true",
                    help="the authors' budget: 24,000 batches, 10 seeds, full grids, lrs 1e-5 5e-5 1e-4")
    sw.add_argument("--batches", type=int, help=f"batches per model (default {d.batches}; paper 24000)")
    sw.add_argument("--seeds", type=int, help=f"seeds per grid point, 0..N-1 (default {d.seeds}; paper 10)")
    sw.add_argument("--betas", type=float, nargs="*", metavar="B",
                    help="beta-VAE grid (default: the paper's 12 values; no values: no beta-VAE rows)")
    sw.add_argument("--gammas", type=float, nargs="*", metavar="G",
                    help="CurvVAE grid (default: the paper's 16 values; no values: no CurvVAE rows)")
    sw.add_argument("--lrs", type=float, nargs="+", metavar="LR",
                    help=f"learning rates (default {' '.join(f'{v:g}' for v in d.lrs)}; "
                         f"paper {' '.join(f'{v:g}' for v in PAPER_LRS)})")
    sw.add_argument("--pca-dims", type=int, nargs="*", metavar="D",
                    help=f"PCA latent dims (default {' '.join(map(str, d.pca_dims))})")
    sw.add_argument("--curvvae-beta", type=float, help=f"beta of the CurvVAE rows (default {d.curvvae_beta:g})")
    sw.add_argument("--curv-step", type=float, help=f"finite-difference step in latent units (default {d.curv_step:g})")
    sw.add_argument("--train-points", type=int, help=f"poses drawn for training (default {d.train_points})")
    sw.add_argument("--split-seed", type=int, help=f"seed of the train/test draw (default {d.split_seed})")
    sw.add_argument("--units", choices=("paper", "project"),
                    help="normalisation: paper (default; the authors' s, so Fig. 4's scale) or project "
                         "(the data set's own normaliser)")
    sw.add_argument("--trainer", choices=("auto", "ensemble", "sequential"),
                    help="auto (default): ensemble on a GPU; on a CPU whichever a short calibration finds faster")
    sw.add_argument("--device", choices=("auto", "cpu", "cuda"), help="auto (default): cuda when torch sees one")
    sw.add_argument("--group-size", type=int, help="models per ensemble (default 512 on a GPU, 16 on a CPU)")
    sw.add_argument("--workers", type=int,
                    help="CPU: single-model trainer processes, one core each (default: one per core; "
                         "1: train in this process with all cores)")
    sw.add_argument("--quiet", action="store_true", help="no per-model lines")
    sw.add_argument("--json", action="store_true", help="last line: the summary as JSON")
    sw.set_defaults(func=run_sweep_command)
    return sw


def _error(e) -> int:
    print(f"error: {e}", file=sys.stderr)
    return EXIT_USAGE


def _config(args) -> SweepConfig:
    base = SweepConfig.paper() if args.paper else SweepConfig()
    given = {name: getattr(args, name) for name in _OVERRIDES if getattr(args, name) is not None}
    return replace(base, **given)


def _fmt_stats(s: dict | None) -> str:
    if not s:
        return "—"
    return f"{s['mean']:.4f} ± {s['std']:.4f} (n={s['n']}, {s['min']:.4f}..{s['max']:.4f})"


def _hyper(p: dict) -> str:
    return (f"γ={p['gamma']:g} β={p['beta']:g}" if p["gamma"] else f"β={p['beta']:g}") + f" lr={p['lr']:g}"


def _progress(quiet: bool):
    if quiet:
        return None

    def show(done: int, total: int, row: dict) -> None:
        if row["family"] == "pca":
            what = f"pca {row['latent_dim']}-D"
        else:
            what = f"{row['family']} {_hyper(row)} seed {row['seed']}"
        result = (f"train {row['train_rmse']:.4f} test {row['test_rmse']:.4f}" if row["status"] == "ok"
                  else f"DIVERGED ({row.get('note', '')[:80]})")
        secs = f" ({row['seconds']:.1f} s)" if row.get("seconds") else ""
        print(f"[{done}/{total}] {what}: {result}{secs}", flush=True)

    return show


def run_sweep_command(args) -> int:
    try:
        cfg = _config(args)
        demos = DemoSet.load(args.data)
        run = run_sweep(demos, cfg, args.out, progress=_progress(args.quiet))
    except (DataError, ValueError, OSError) as e:
        return _error(e)
    s = run.summary
    n_vae = sum(r["family"] != "pca" for r in run.rows)
    cal = run.calibration
    how = run.trainer
    if cal:
        how += (f" (calibration: single-model {cal['sequential_ms_per_model_batch']:.2f} vs ensemble "
                f"{cal['ensemble_ms_per_model_batch']:.2f} ms per model-batch)")
    print(f"Fig. 4 sweep: {n_vae} VAEs + {len(run.rows) - n_vae} PCA models ({run.trained} trained now, "
          f"{run.skipped} already in {CSV_NAME}) in {run.seconds:.0f} s on {run.device}; trainer {how}")
    print(f"RMSE in {s['units']} units (s = {s['scale_s']:.3g}; multiply by {s['rmse_to_project_units']:.3g} "
          "for the data set's own normalised units); spread over seeds")
    paper = s["paper"]
    print(f"  {'':<14}{'grid point':<30}{'test RMSE: mean ± sd (n, min..max)':<42}{'train':>8}  paper test")
    for family, name, ref in (("curvvae", "best CurvVAE", paper["best_curvvae_test"]),
                              ("betavae", "best β-VAE", paper["best_betavae_test"])):
        best = s[family].get("best")
        if best is None:
            print(f"  {name:<14}{'(no rows)':<30}")
            continue
        print(f"  {name:<14}{_hyper(best):<30}{_fmt_stats(best['test']):<42}{best['train']['mean']:>8.4f}  ≈{ref:g}")
    for d, v in s["pca"].items():
        ref = paper["pca_test"].get(int(d))
        print(f"  {'PCA ' + d + '-D':<14}{'(deterministic)':<30}{v['test_rmse']:<42.4f}{v['train_rmse']:>8.4f}  "
              + (f"{ref:g}" if ref is not None else ""))
    rel = [f"{name} {s[f]['vs_pca3_percent']:+.1f} %" for f, name in (("curvvae", "best CurvVAE"),
                                                                      ("betavae", "best β-VAE"))
           if "vs_pca3_percent" in s.get(f, {})]
    if rel:
        print("  vs PCA 3-D test RMSE: " + ", ".join(rel) + "  (paper: CurvVAE ≈ −8 %, β-VAE ≥ 0 %)")
    diverged = s["curvvae"]["diverged"] + s["betavae"]["diverged"]
    if diverged:
        print(f"  {diverged} model(s) diverged (status 'diverged' in {CSV_NAME}, left out of the statistics)")
    print(f"wrote {args.out / CSV_NAME}, {args.out / SUMMARY_NAME}, {args.out / FIGURE_NAME}")
    if args.json:
        print(json.dumps({"out": str(args.out), "csv": str(args.out / CSV_NAME),
                          "figure": str(args.out / FIGURE_NAME), **s}))
    return 0
