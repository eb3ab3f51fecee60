"""Sweep training speed: time per model-batch of the Fig. 4 pose model, sweep trainer vs single-model trainer.

    python bench/sweep_speed.py [--models 4] [--batches 500] [--rounds 2]

Setting (paper section III-C, Fig. 4): the CurvVAE pose model, encoder 7 -> 1000 -> (3, 3), decoder
3 -> 1000 -> 7, batches of 256 poses drawn from the 200 training poses, 512 curvature samples per
batch, beta 1e-5, gamma 1e-3, Adam lr 1e-4, curvature step 0.5, on the cleaned default synthetic
set in the sweep's units. In one run, alternating, each `rounds` times (the best round counts):

  single    the single-model trainer one model after another (train_vae: the fused C trainer,
            every core on one model)
  sweep     what `curvvae sweep` runs on a CPU: one single-threaded fused trainer per core, the
            models spread over worker processes (curvvae.sweep.WorkerPool), wall time
  ensemble  the vectorised ensemble (curvvae.models.ensemble) on the CPU, `models` members
  GPU       where torch sees one: the ensemble of --gpu-models members vs the same code with one
            member at a time; otherwise reported as not measured

Prints ms per model-batch for each, the goal (<= 4 ms on 2 cores: the paper's Fig. 4 sweep, 870 models x
24,000 batches, then runs in about a day; the authors' trainer takes 11.75 ms per batch of this setting,
the reference in docs/benchmarks.md) and the load average before and after (other work on the machine
slows every figure). The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

GOAL_MS = 4.0
AUTHORS_MS = 11.75  # the authors' trainer for this setting on 2 cores: the reference figure (docs/benchmarks.md)
GPU_GOAL_RATIO = 20.0


def _setup(tmp: Path):
    from curvvae.data.clean import clean_dataset
    from curvvae.data.synth import synthesize
    from curvvae.sweep import SweepConfig, pose_data

    synthesize(tmp / "raw", subjects=12, seed=0)
    demos = clean_dataset(tmp / "raw").demos
    cfg = SweepConfig(batches=1)
    return cfg, pose_data(demos, cfg)


def _members(cfg, n: int, batches: int):
    from dataclasses import replace

    row = dict(beta=1e-5, gamma=1e-3, lr=1e-4)
    return [(cfg.vae_config(row), replace(cfg.train_config({**row, "seed": s}), batches=batches, log_every=batches))
            for s in range(n)]


def _train_in_worker(member) -> float:
    from curvvae.sweep.training import _WORKER  # what the pool's workers hold: the config and the data
    from curvvae.train import train_vae

    mc, tc = member
    return train_vae(mc, tc, _WORKER["data"].train, None, progress=False).seconds


def time_single(cfg, data, n: int, batches: int) -> float:
    from curvvae.train import train_vae

    train_vae(*_members(cfg, 1, 5)[0], data.train, None, progress=False)  # warm-up
    t0 = time.perf_counter()
    for mc, tc in _members(cfg, n, batches):
        train_vae(mc, tc, data.train, None, progress=False)
    return (time.perf_counter() - t0) / (n * batches)


def time_sweep(pool, cfg, n: int, batches: int) -> float:
    pool.map(_train_in_worker, _members(cfg, pool.workers, 5))  # every worker warm
    t0 = time.perf_counter()
    pool.map(_train_in_worker, _members(cfg, n, batches))
    return (time.perf_counter() - t0) / (n * batches)


def time_ensemble(cfg, data, n: int, batches: int, device: str) -> float:
    import torch

    from curvvae.models.ensemble import train_ensemble

    train_ensemble(_members(cfg, n, 3), data.train, device=device)
    if device == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    train_ensemble(_members(cfg, n, batches), data.train, device=device)  # synchronises before it returns
    return (time.perf_counter() - t0) / (n * batches)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=int, default=4, help="models per measurement (default 4)")
    ap.add_argument("--batches", type=int, default=500, help="batches per model (default 500)")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds; the best counts (default 2)")
    ap.add_argument("--gpu-models", type=int, default=256, help="ensemble members on a GPU (default 256)")
    ap.add_argument("--gpu-batches", type=int, default=200)
    args = ap.parse_args()

    import torch

    from curvvae.models import fused
    from curvvae.sweep import WorkerPool

    load_before = os.getloadavg()
    cores = len(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory() as tmp:
        cfg, data = _setup(Path(tmp))
    pool = WorkerPool(min(cores, args.models), cfg, data)
    runs = {"single": [], "sweep": [], "ensemble": []}
    try:
        for _ in range(args.rounds):
            runs["single"].append(1000 * time_single(cfg, data, args.models, args.batches))
            runs["sweep"].append(1000 * time_sweep(pool, cfg, args.models, args.batches))
        # the ensemble once, with a fifth of the batches: on a CPU it is several times slower
        runs["ensemble"].append(1000 * time_ensemble(cfg, data, args.models, max(args.batches // 5, 20), "cpu"))
    finally:
        pool.close()
    gpu = None
    if torch.cuda.is_available():
        many = 1000 * time_ensemble(cfg, data, args.gpu_models, args.gpu_batches, "cuda")
        one = 1000 * time_ensemble(cfg, data, 1, args.gpu_batches, "cuda")
        gpu = {"device": torch.cuda.get_device_name(0), "members": args.gpu_models,
               "ensemble_ms_per_model_batch": many, "one_at_a_time_ms_per_model_batch": one, "ratio": one / many,
               "goal_ratio": GPU_GOAL_RATIO, "met": one / many >= GPU_GOAL_RATIO}
    load_after = os.getloadavg()

    best = {k: min(v) for k, v in runs.items()}
    print(f"Fig. 4 pose CurvVAE: 256 poses/batch, 512 curvature samples, 1000 hidden; {args.models} models x "
          f"{args.batches} batches per measurement, {args.rounds} rounds, {cores} cores"
          + f"; kernels built for {fused.variant()}")
    print(f"{'trainer':<40}{'ms / model-batch':>18}  rounds")
    labels = {"single": "single-model, one after another", "sweep": f"sweep: {min(cores, args.models)} "
              "single-threaded workers", "ensemble": "vectorised ensemble on the CPU"}
    for k, label in labels.items():
        print(f"{label:<40}{best[k]:>18.2f}  " + ", ".join(f"{v:.2f}" for v in runs[k]))
    met = best["sweep"] <= GOAL_MS
    print(f"sweep trainer {best['sweep']:.2f} ms per model-batch: goal <= {GOAL_MS:g} ms "
          f"{'met' if met else 'NOT met'}; "
          f"{AUTHORS_MS / best['sweep']:.1f}x the authors' trainer ({AUTHORS_MS} ms); "
          f"{best['single'] / best['sweep']:.2f}x the single-model trainer one after another; "
          f"the ensemble is {best['ensemble'] / best['sweep']:.1f}x slower on this CPU")
    if gpu:
        print(f"GPU {gpu['device']}: ensemble of {gpu['members']} {gpu['ensemble_ms_per_model_batch']:.3f} ms per "
              f"model-batch, one at a time {gpu['one_at_a_time_ms_per_model_batch']:.3f} ms: {gpu['ratio']:.1f}x "
              f"(goal >= {GPU_GOAL_RATIO:g}x {'met' if gpu['met'] else 'NOT met'})")
    else:
        print(f"GPU: none visible to torch {torch.__version__}: the ensemble's GPU rate was NOT measured")
    print(f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f} (1 min; >1 means other work shared "
          "the cores)")
    print(json.dumps({"bench": "sweep_speed", "models": args.models, "batches": args.batches, "cores": cores,
                      "ms_per_model_batch": best, "rounds": runs, "goal_ms": GOAL_MS, "met": met,
                      "authors_ms": AUTHORS_MS, "kernels": fused.variant(), "gpu": gpu,
                      "loadavg_before": load_before[0], "loadavg_after": load_after[0]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
