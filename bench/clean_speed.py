"""Benchmark: clean the default synthetic set (12 subjects); goal < 10 s. Last line is JSON."""

from __future__ import annotations

import json
import tempfile
import time

from curvvae.data.clean import clean_dataset
from curvvae.data.synth import synthesize

GOAL_S = 10.0


def main(repeats: int = 3) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        summary = synthesize(tmp, subjects=12, seed=0)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            result = clean_dataset(tmp)
            times.append(time.perf_counter() - t0)
    best = min(times)
    print(f"cleaned {summary['recordings']} recordings -> {len(result.demos.ids)} attempts: "
          f"best of {repeats} {best:.2f} s (goal < {GOAL_S:.0f} s) {'MET' if best < GOAL_S else 'MISSED'}")
    out = {"bench": "clean_speed", "seconds": round(best, 3), "goal_s": GOAL_S, "met": best < GOAL_S,
           "recordings": summary["recordings"], "attempts": len(result.demos.ids),
           "precision": result.precision, "recall": result.recall, "runs_s": [round(t, 3) for t in times]}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
