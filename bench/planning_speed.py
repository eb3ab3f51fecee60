"""Planning time for 64 learned waypoints: placement, approach, IK, speed limits, Ruckig, checks.

    python bench/planning_speed.py [--plans 200]

Plans the shipped CurvVAE's trajectories for latents drawn from its training
latents' distribution, from the home pose (the approach adds ~30-50 waypoints
to the 64 learned ones), in-process (the planner core, what `planner/plan`
runs after the model server answers). Goal (issue #5): p50 <= 20 ms.
Last line JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import curvvae
from curvvae import artifact
from curvvae.robot import HOME_Q_RAD
from curvvae.robot.kinematics import Kinematics
from services.planner.core import PlanError, Planner

GOAL_P50_MS = 20.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plans", type=int, default=200)
    args = ap.parse_args()
    model = artifact.load(Path(curvvae.__file__).parent / "default_models" / "curvvae")
    stats = model.meta["latent_stats"]
    rng = np.random.default_rng(0)
    z = rng.multivariate_normal(stats["mean"], np.asarray(stats["cov"]), size=args.plans)
    poses = model.decode(z, 64)
    t = np.linspace(0.0, 6.4, 64)
    planner = Planner(Kinematics())
    home = np.array(HOME_Q_RAD)
    planner.plan(poses[0], t, home)  # warm up
    total, ik, ruckig, sizes, refused = [], [], [], [], 0
    for k in range(args.plans):
        t0 = time.perf_counter()
        try:
            plan = planner.plan(poses[k], t, home)
        except PlanError:
            refused += 1
            continue
        total.append(time.perf_counter() - t0)
        ik.append(plan.report.ik_s)
        ruckig.append(plan.report.ruckig_s)
        sizes.append(len(plan.q_rad))
    ms = lambda a, q: float(np.percentile(np.asarray(a) * 1e3, q))  # noqa: E731
    p50 = ms(total, 50)
    print(f"{len(total)} plans of 64 learned waypoints (+ approach: {int(np.median(sizes))} waypoints in all, "
          f"median), {refused} refused")
    print(f"planning p50 {p50:.2f} ms, p99 {ms(total, 99):.2f} ms (IK p50 {ms(ik, 50):.2f} ms, "
          f"Ruckig p50 {ms(ruckig, 50):.2f} ms); goal p50 <= {GOAL_P50_MS} ms: {'met' if p50 <= GOAL_P50_MS else 'NOT met'}")
    print(json.dumps({"bench": "planning_speed", "plans": len(total), "refused": refused,
                      "waypoints_median": int(np.median(sizes)), "p50_ms": p50, "p99_ms": ms(total, 99),
                      "ik_p50_ms": ms(ik, 50), "ruckig_p50_ms": ms(ruckig, 50), "goal_p50_ms": GOAL_P50_MS,
                      "met": p50 <= GOAL_P50_MS}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
