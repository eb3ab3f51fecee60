"""The feasibility map without Zenoh: the planner's verdict over a 2-D slice of the latent box.

    FeasibilityRequest --slice_latents--> n x n latents --(the adapter: one batch TrajectoryRequest)-->
        TrajectoryReply --FeasibilityMap.judge--> per cell: the dry run's verdict, the start tilt, the
        planned duration --> FeasibilityReply

A cell's verdict is the dry run's (adapter.PlannerAdapter._plan), by the same two calls: a latent the
model server flags as out of its model's distribution is refused (`ood_flagged`) unless the planner's
`allow_out_of_distribution` is on, and the rest is `Planner.plan` of its decoded motion from the arm's
pose, whose PlanError code is the verdict. `Planner.plan` runs in a pool of worker processes (pinocchio
and numpy hold the GIL), each with its own Planner of the same configuration, at a lower CPU priority
than the planner's execution path. The start tilt is `curvvae.fork.start_tilt_deg` of the decoded motion.

The cache: a map is a function of the decoded motions (so of the model's weights), the model server's
flags, the timing (`duration_s` / `fastest`), the out-of-distribution setting and the arm's pose. Every
query decodes its slice again (one batch query, milliseconds), and a reply is served from the cache only
where all of these are equal and the arm is within `same_pose_rad` of the pose the map was planned from
(every joint): the reply's `q_rad` says which pose that is. A reloaded model decodes differently and is
never served an old map.

Never imports zenoh; never moves anything.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import hashlib
import multiprocessing
import os
import threading
import time

import numpy as np

from curvvae.robot.gen3 import ForkMount, JointLimits
from curvvae.robot.kinematics import Kinematics
from curvvae.fork import start_tilt_deg
from curvvae_proto.messages import (FEASIBILITY_PLANNED, OUT_OF_DISTRIBUTION_FLAGS, FeasibilityReply,
                                    FeasibilityRequest, TrajectoryReply)

from .core import PlanError, Planner, PlannerConfig

__all__ = ["VERDICT_CODES", "OUT_OF_DISTRIBUTION", "ood_flagged", "slice_latents", "plan_cells", "FeasibilityMap"]

OUT_OF_DISTRIBUTION = "latent_out_of_distribution"  # the dry run's refusal of a flagged latent (adapter)
# The verdicts, in the order of FeasibilityReply.verdict_codes: "planned", then every code a dry run refuses
# one latent with (the rest, e.g. no robot state or a model server that does not answer, refuse the map).
VERDICT_CODES = (FEASIBILITY_PLANNED, OUT_OF_DISTRIBUTION, "ik_residual", "joint_limit", "transfer_too_low",
                 "joint_speed", "timing_failed", "bad_trajectory")


def ood_flagged(flags) -> bool:
    """Whether the model server's flags for a latent are ones the planner refuses (OUT_OF_DISTRIBUTION_FLAGS)."""
    return any(f in OUT_OF_DISTRIBUTION_FLAGS for f in flags)


def slice_latents(request: FeasibilityRequest) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The slice's x (n,), y (n,) and its n*n latents (n*n, L), row-major with y outer: cell [iy][ix] is
    latents[iy * n + ix], `request.latent` with coordinate axes[0] = x[ix] and axes[1] = y[iy]."""
    n = request.n
    x = np.linspace(request.lo[0], request.hi[0], n)
    y = np.linspace(request.lo[1], request.hi[1], n)
    z = np.tile(request.latent, (n * n, 1))
    z[:, request.axes[0]] = np.tile(x, n)
    z[:, request.axes[1]] = np.repeat(y, n)
    return x, y, z


# --- the worker processes --------------------------------------------------------------------------------

_PLANNER: Planner | None = None
_ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _start_worker(mount: ForkMount, limits: JointLimits, config: PlannerConfig, nice: int) -> None:
    global _PLANNER
    if nice:
        os.nice(nice)
    _PLANNER = Planner(Kinematics(mount, limits), config)


def _plan_cells(poses: np.ndarray, t_s: np.ndarray, q_now: np.ndarray, fastest: bool) -> list[tuple[str, float]]:
    return plan_cells(_PLANNER, poses, t_s, q_now, fastest)


def _ready() -> bool:
    return _PLANNER is not None


@dataclasses.dataclass
class _Entry:
    q_rad: np.ndarray
    reply: FeasibilityReply


class FeasibilityMap:
    """Judges slices in a pool of `workers` planner processes (0: in the calling thread), caching `cache_size`
    maps. Thread-safe; `close()` ends the pool."""

    def __init__(self, planner: Planner, *, workers: int = 2, cache_size: int = 32, same_pose_rad: float = 1e-4,
                 allow_out_of_distribution: bool = False, nice: int = 10, cells_per_task: int = 8):
        self.planner, self.workers, self.cache_size = planner, workers, cache_size
        self.same_pose_rad, self.allow_ood, self.nice = same_pose_rad, allow_out_of_distribution, nice
        self.cells_per_task = cells_per_task
        self._cache: collections.OrderedDict[bytes, list[_Entry]] = collections.OrderedDict()
        self._lock = threading.Lock()
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._warm: list[concurrent.futures.Future] = []
        self.hits = self.misses = 0

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def start(self) -> None:
        """Start the worker processes now (else the first map does) and wait until each has its planner."""
        if self._workers() is not None:
            for f in self._warm:
                f.result()

    def _workers(self) -> concurrent.futures.ProcessPoolExecutor | None:
        if self.workers <= 0:
            return None
        with self._lock:
            if self._pool is None:
                # spawn, not fork: this process runs Zenoh's threads. One BLAS thread per worker: the workers
                # are the parallelism (a second thread each only contends for the same cores). The processes
                # start at the first submit, which happens here, with that environment.
                saved = {k: os.environ.get(k) for k in _ONE_THREAD}
                os.environ.update(_ONE_THREAD)
                try:
                    pool = concurrent.futures.ProcessPoolExecutor(
                        max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                        initializer=_start_worker,
                        initargs=(self.planner.kin.mount, self.planner.kin.limits, self.planner.config, self.nice))
                    self._warm = [pool.submit(_ready) for _ in range(self.workers)]
                finally:
                    for k, v in saved.items():
                        if v is None:
                            os.environ.pop(k, None)
                        else:
                            os.environ[k] = v
                self._pool = pool
            return self._pool

    # --- the map -------------------------------------------------------------------------------------

    def judge(self, request: FeasibilityRequest, reply: TrajectoryReply, q_now: np.ndarray) -> FeasibilityReply:
        """The map of `request` from the decoded slice `reply` (its n*n motions in slice_latents' order) for an
        arm at q_now (7,): from the cache where everything it depends on is the same (module docstring)."""
        t0 = time.perf_counter()
        q_now = np.asarray(q_now, dtype=np.float64)
        key = self._key(request, reply)
        with self._lock:
            for e in self._cache.get(key, ()):
                if float(np.abs(e.q_rad - q_now).max()) <= self.same_pose_rad:
                    self._cache.move_to_end(key)
                    self.hits += 1
                    return dataclasses.replace(e.reply, latent=request.latent, cached=True,
                                               elapsed_s=time.perf_counter() - t0, request_id=request.request_id)
        self.misses += 1
        n = request.n
        cells = n * n
        codes = list(VERDICT_CODES)
        verdict = np.zeros(cells, dtype=int)
        duration = np.zeros(cells)
        todo = []
        for k in range(cells):
            if not self.allow_ood and ood_flagged(reply.flags[k]):
                verdict[k] = codes.index(OUT_OF_DISTRIBUTION)
            else:
                todo.append(k)
        fastest = bool(request.fastest)
        results = self._plan(reply.poses[todo], reply.t_s, q_now, fastest)
        for k, (code, d) in zip(todo, results):
            if code not in codes:  # a refusal this list does not know yet: appended, never dropped
                codes.append(code)
            verdict[k], duration[k] = codes.index(code), d
        tilt = np.array([start_tilt_deg(reply.poses[k]) for k in range(cells)])
        x, y, _ = slice_latents(request)
        out = FeasibilityReply(
            model=reply.model, latent=request.latent, axes=list(request.axes), n=n, x=x, y=y, verdict_codes=codes,
            verdict=verdict.reshape(n, n).tolist(), tilt_deg=np.clip(tilt, 0.0, 180.0).reshape(n, n),
            duration_s=duration.reshape(n, n), latent_mahalanobis=np.asarray(reply.latent_mahalanobis).reshape(n, n),
            q_rad=q_now, elapsed_s=time.perf_counter() - t0, cached=False, request_id=request.request_id)
        with self._lock:
            entries = self._cache.setdefault(key, [])
            entries.append(_Entry(q_now.copy(), out))
            self._cache.move_to_end(key)
            while sum(len(v) for v in self._cache.values()) > self.cache_size:
                oldest = next(iter(self._cache))
                if len(self._cache[oldest]) > 1:
                    self._cache[oldest].pop(0)
                else:
                    del self._cache[oldest]
        return out

    def _plan(self, poses: np.ndarray, t_s: np.ndarray, q_now: np.ndarray, fastest: bool) -> list[tuple[str, float]]:
        pool = self._workers()
        if pool is None or len(poses) == 0:
            return plan_cells(self.planner, poses, t_s, q_now, fastest)
        step = self.cells_per_task
        futures = [pool.submit(_plan_cells, poses[i:i + step], t_s, q_now, fastest)
                   for i in range(0, len(poses), step)]
        out = []
        for f in futures:
            out.extend(f.result())
        return out

    def _key(self, request: FeasibilityRequest, reply: TrajectoryReply) -> bytes:
        """A digest of everything a map depends on but the arm's pose (module docstring)."""
        h = hashlib.blake2b(digest_size=32)
        for part in (reply.model, str(request.n), str(list(request.axes)), str(bool(request.fastest)),
                     str(bool(self.allow_ood)), repr(reply.flags)):
            h.update(part.encode())
            h.update(b"\0")
        held = np.array(request.latent)
        held[list(request.axes)] = 0.0  # the current latent's place on the axes changes nothing in the map
        for a in (held, request.lo, request.hi, reply.t_s, reply.poses, reply.latent_mahalanobis):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        return h.digest()


def plan_cells(planner: Planner, poses: np.ndarray, t_s: np.ndarray, q_now: np.ndarray,
               fastest: bool) -> list[tuple[str, float]]:
    """Planner.plan of each motion (k, n, 7) from q_now: (its PlanError code or "planned", the plan's duration)."""
    out = []
    for p in poses:
        try:
            plan = planner.plan(p, t_s, q_now, fastest=fastest)
        except PlanError as e:
            out.append((e.code, 0.0))
        else:
            out.append((FEASIBILITY_PLANNED, plan.report.duration_s))
    return out
