"""Feasibility map: the planner's verdict over a 41 x 41 slice of the latent box, through the real stack.

    python bench/feasibility_map.py [--n 41] [--model curvvae] [--axes 1 2] [--workers 2] [--nice 10] [--core]

Starts a private stack (model server, sim robot at the home pose, rt controller, planner; own ports),
and asks the planner's `planner/feasibility` queryable for the slice over latents `--axes` through the
model's latent mean, spanning the mean +- 3 standard deviations of its latent Gaussian (the console's
slider box), every other latent held at the mean. Measured from the client: the first map as soon as the
planner is ready (its worker processes start with it and may still be starting; `--core`: the first map
starts them), the same slice planned again once they run (held coordinate moved by 1e-9, so nothing
is cached), and the cached re-query. Goal: the 41 x 41 map in <= 10 s on 2 cores, a wait a console user sits
through for a new slice.
`--core`: the same three maps without the stack or Zenoh, the model server's core decoding and the
planner's FeasibilityMap judging in this process (the engine alone, with both cores to itself: no sim
or controller running beside it). Last line JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from curvvae_proto.messages import ErrorReply, FeasibilityReply, FeasibilityRequest, ModelInfo  # noqa: E402
from services.system.stack import Stack, free_offset  # noqa: E402

GOAL_S = 10.0


def ask(session, key: str, request: FeasibilityRequest, timeout_s: float = 600.0) -> tuple[FeasibilityReply, float]:
    t0 = time.perf_counter()
    replies = list(session.get(key, payload=request.encode(), timeout=timeout_s))
    wall = time.perf_counter() - t0
    if not replies:
        raise SystemExit(f"no reply on {key}")
    r = replies[0]
    if r.ok is None:
        raw = r.err.payload.to_bytes()
        try:
            err = ErrorReply.decode(raw)
            raise SystemExit(f"the planner refused the map: {err.code}: {err.message}")
        except ValueError:
            raise SystemExit(f"no map: {raw[:200]!r}") from None
    return FeasibilityReply.decode(r.ok.payload.to_bytes()), wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=41, help="grid points per axis")
    ap.add_argument("--model", default="curvvae")
    ap.add_argument("--axes", type=int, nargs=2, default=(1, 2))
    ap.add_argument("--workers", type=int, default=2, help="the planner's feasibility_workers")
    ap.add_argument("--nice", type=int, default=10, help="the planner's feasibility_nice")
    ap.add_argument("--core", action="store_true", help="the engine alone: no stack, no Zenoh")
    ap.add_argument("--logs", help="keep the services' logs in this folder (default: a temporary one)")
    args = ap.parse_args()
    if args.core:
        return core(args)
    with tempfile.TemporaryDirectory(prefix="feasibility-bench-") as tmp:
        logs = args.logs or tmp
        st = Stack(port_offset=free_offset(), metrics_base_port=0, log_dir=logs,
                   args={"planner": ["--feasibility-workers", str(args.workers), "--feasibility-nice", str(args.nice)]})
        st.start()
        try:
            with st.session("bench_feasibility") as session:
                st.wait_ready(session, 300)
                time.sleep(1.0)  # the planner's first robot states
                info = ModelInfo.decode(list(session.get(st.keys.model_info(args.model), timeout=10))[0]
                                        .ok.payload.to_bytes()).info
                stats = info["latent_stats"]  # the training latents', or the prior N(0, I)
                mean = np.asarray(stats["mean"], dtype=np.float64)
                std = np.asarray(stats["std"], dtype=np.float64)
                dim = len(mean)
                ax = list(args.axes)
                lo, hi = mean[ax] - 3 * std[ax], mean[ax] + 3 * std[ax]
                key = st.keys.planner_feasibility

                def request(latent):
                    return FeasibilityRequest(latent=latent, axes=ax, lo=lo, hi=hi, n=args.n, model=args.model)

                cold, cold_wall = ask(session, key, request(mean))
                other = mean.copy()
                held = next(i for i in range(dim) if i not in ax)
                other[held] += 1e-9
                warm, warm_wall = ask(session, key, request(other))
                again, again_wall = ask(session, key, request(other))
        finally:
            st.stop()
    return report(args, "through the stack", cold, cold_wall, warm, warm_wall, again, again_wall)


def core(args) -> int:
    """The three maps of main() with the engine alone: ModelService decodes, FeasibilityMap judges."""
    import curvvae
    from curvvae.robot import HOME_Q_RAD
    from curvvae.robot.kinematics import Kinematics
    from curvvae_proto.messages import TrajectoryRequest
    from services.model_server.core import ModelService, ModelStore
    from services.planner.config import PlannerSettings
    from services.planner.core import Planner
    from services.planner.feasibility import FeasibilityMap, slice_latents

    store = ModelStore(Path(curvvae.__file__).parent / "default_models")
    store.reload()
    service = ModelService(store)
    stats = service.info(args.model).info["latent_stats"]
    mean, std = np.asarray(stats["mean"], dtype=np.float64), np.asarray(stats["std"], dtype=np.float64)
    ax = list(args.axes)
    settings = PlannerSettings(feasibility_workers=args.workers, feasibility_nice=args.nice)
    planner = Planner(Kinematics(settings.robot.mount()), settings.planner_config())
    maps = FeasibilityMap(planner, workers=settings.feasibility_workers, cache_size=settings.feasibility_cache,
                          same_pose_rad=settings.feasibility_same_pose_rad, nice=settings.feasibility_nice)
    q = np.array(HOME_Q_RAD)

    def one(latent):
        request = FeasibilityRequest(latent=latent, axes=ax, lo=mean[ax] - 3 * std[ax], hi=mean[ax] + 3 * std[ax],
                                     n=args.n, model=args.model)
        t0 = time.perf_counter()
        reply = service.trajectory(TrajectoryRequest(latents=slice_latents(request)[2], model=args.model,
                                                     n_waypoints=settings.n_waypoints, duration_s=settings.duration_s))
        out = maps.judge(request, reply, q)
        return out, time.perf_counter() - t0

    try:
        cold, cold_wall = one(mean)
        other = mean.copy()
        other[next(i for i in range(len(mean)) if i not in ax)] += 1e-9
        warm, warm_wall = one(other)
        again, again_wall = one(other)
    finally:
        maps.close()
    return report(args, "the engine alone (no stack)", cold, cold_wall, warm, warm_wall, again, again_wall)


def report(args, where, cold, cold_wall, warm, warm_wall, again, again_wall) -> int:
    ax = list(args.axes)
    counts = {c: int((np.asarray(warm.verdict) == i).sum()) for i, c in enumerate(warm.verdict_codes)}
    counts = {c: k for c, k in counts.items() if k}
    same = cold.verdict == warm.verdict
    moved = float(np.abs(cold.q_rad - warm.q_rad).max())
    print(f"feasibility map {args.n} x {args.n} {where}, model {args.model}, axes {ax}, box mean +- 3 std, home "
          f"pose, {args.workers} worker processes at nice {args.nice}, {os.cpu_count()} cores")
    print(f"  first map after start:                      {cold_wall:.2f} s")
    print(f"  map (workers running, not cached):          {warm_wall:.2f} s (planner: {warm.elapsed_s:.2f} s)  "
          f"goal <= {GOAL_S:g} s: {'met' if warm_wall <= GOAL_S else 'MISSED'}")
    print(f"  cached re-query:                            {again_wall * 1e3:.0f} ms (cached={again.cached})")
    print(f"  verdicts: {counts}; the two maps agree: {same} (the arm moved {moved:.1e} rad between them)")
    print(json.dumps({"n": args.n, "model": args.model, "axes": ax, "workers": args.workers, "nice": args.nice,
                      "where": "core" if args.core else "stack",
                      "first_s": round(cold_wall, 3), "map_s": round(warm_wall, 3),
                      "planner_s": round(warm.elapsed_s, 3), "cached_s": round(again_wall, 4),
                      "cached": again.cached, "goal_s": GOAL_S, "met": warm_wall <= GOAL_S, "verdicts": counts,
                      "maps_agree": same, "arm_moved_rad": moved}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
