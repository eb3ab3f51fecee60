"""Training speed of the paper's trajectory-model setting on this machine.

    python bench/train_speed.py [--batches 1000]

Setting (paper section IV-C): batches of 256 pairs, beta = gamma = 1e-3,
512 curvature samples per batch, 1000 hidden units, latent 3, Adam, on the
cleaned default synthetic demonstrations. Each trainer runs in its own
process so that its peak memory is its own:

  fused     the library's trainer (fused C kernels for the whole loss)
  autograd  the same losses through plain PyTorch autograd, the
            straightforward implementation (TrainConfig(fused="off"))

Prints seconds per 1,000 batches and peak resident memory for both and
compares with the goal (<= 4 s per 1,000 batches); the last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOAL_S_PER_1000 = 4.0
REFERENCE_S_PER_1000 = 16.0  # a straightforward public implementation on 2 cores: the reference (docs/benchmarks.md)


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def worker(data: Path, mode: str, batches: int) -> dict:
    from curvvae.data.demos import DemoSet
    from curvvae.models import fused
    from curvvae.models.vae import VAEConfig
    from curvvae.train import TrainConfig, train_vae

    demos = DemoSet.load(data)
    x, t = demos.normalised(), demos.t
    cfg = VAEConfig(data_dim=demos.dim)  # paper defaults: 1000 hidden, beta = gamma = 1e-3, 512 samples
    warm = TrainConfig(batches=20, fused="on" if mode == "fused" else "off")
    train_vae(cfg, warm, x, t, progress=False)  # loads the kernels, warms caches
    before = _rss_mb()
    result = train_vae(cfg, TrainConfig(batches=batches, fused=warm.fused), x, t, progress=False)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"mode": mode, "fused": result.fused, "kernels": fused.variant(), "batches": batches, "seconds": result.seconds,
            "s_per_1000": 1000 * result.seconds / batches, "peak_rss_mb": peak,
            "rss_before_training_mb": before, "final_recon": result.final["recon"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, default=1000)
    ap.add_argument("--worker", choices=("fused", "autograd"), help=argparse.SUPPRESS)
    ap.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.data, args.worker, args.batches)))
        return 0

    from curvvae.data.clean import clean_dataset
    from curvvae.data.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        synthesize(Path(tmp) / "raw", subjects=12, seed=0)
        data = Path(tmp) / "clean.npz"
        clean_dataset(Path(tmp) / "raw").demos.save(data)
        runs = {}
        for mode in ("fused", "autograd"):
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, __file__, "--worker", mode, "--data", str(data),
                                  "--batches", str(args.batches)], capture_output=True, text=True, check=True)
            runs[mode] = json.loads(out.stdout.strip().splitlines()[-1])
            runs[mode]["wall_s"] = time.perf_counter() - t0

    f, a = runs["fused"], runs["autograd"]
    print(f"paper trajectory setting: 256 pairs/batch, 512 curvature samples, 1000 hidden, {args.batches} batches; "
          f"kernels built for {f['kernels']}")
    print(f"{'trainer':<10}{'s / 1000 batches':>18}{'peak RSS MB':>13}")
    for r in (f, a):
        print(f"{r['mode']:<10}{r['s_per_1000']:>18.2f}{r['peak_rss_mb']:>13.0f}")
    met = f["s_per_1000"] <= GOAL_S_PER_1000
    print(f"fused is {a['s_per_1000'] / f['s_per_1000']:.1f}x the autograd trainer and "
          f"{REFERENCE_S_PER_1000 / f['s_per_1000']:.1f}x the ~{REFERENCE_S_PER_1000:.0f} s reference; "
          f"goal <= {GOAL_S_PER_1000:.0f} s per 1000 batches: {'met' if met else 'NOT met'}")
    print(json.dumps({"bench": "train_speed", "batches": args.batches, "s_per_1000_fused": f["s_per_1000"],
                      "s_per_1000_autograd": a["s_per_1000"], "peak_rss_mb_fused": f["peak_rss_mb"],
                      "peak_rss_mb_autograd": a["peak_rss_mb"], "goal_s_per_1000": GOAL_S_PER_1000,
                      "met": met, "kernels": f["kernels"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
