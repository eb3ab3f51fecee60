"""The decoder's useful range: raw quaternion norm and start position as |z| grows (curvvae.evaluate.decoder_range).

    python bench/decoder_range.py [ARTIFACT ...] [--directions 256] [--seed 0]

Default: the shipped banana-authors model. Prints a markdown table per model (the one in
services/README.md) and a JSON line last.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import curvvae
from curvvae import artifact
from curvvae.evaluate import decoder_range

RADII = (0, 1, 2, 3, 4, 5, 6, 8, 10)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("artifacts", nargs="*", type=Path,
                   default=[Path(curvvae.__file__).parent / "default_models" / "banana-authors"])
    p.add_argument("--directions", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    out = {}
    for path in args.artifacts:
        rows = decoder_range(artifact.load(path), RADII, args.directions, args.seed)
        out[str(path)] = rows
        print(f"{path.name}: {args.directions} random directions (seed {args.seed}) around the latent statistics' mean")
        print("| \\|z\\| | median \\|‖q_raw‖ − 1\\| | 95th pct | median start offset (mm) |")
        print("|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['radius']:g} | {r['quat_norm_error_median']:.3f} | {r['quat_norm_error_p95']:.3f} "
                  f"| {r['start_offset_mm_median']:.1f} |")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
