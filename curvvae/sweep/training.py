"""How the sweep's rows are trained: the pose data, the device, the trainer choice and the workers.

Data (section III-C): every pose of the clean demonstrations as one 7-D point; `train_points`
(200) drawn with `split_seed` for training, all others for testing; the RMSE of
`curvvae.evaluate.rmse` (noiseless embedding). Units: "paper" normalises as the authors' Fig. 4
code does (s from the largest variance of all seven raw dimensions, see Normaliser.fit), so the
grids' beta and gamma weigh the losses as they did for the authors and RMSEs are on Fig. 4's
scale; "project" uses the data set's own normaliser (s from the positions, ~16x larger on the
synthetic set). The authors' Fig. 4 notebook also fixes the curvature step at 0.5 latent units
(no jitter), unlike the trajectory model's 1e-3 * U(1, 2).

Training: on a GPU the models of one family train as vectorised ensembles
(`curvvae.models.ensemble`). On a CPU the single-model trainer (`curvvae.train.train_vae`, the
fused C trainer) trains one model per core, single-threaded, in worker
processes: no thread ever waits on another, so other load on the machine slows the sweep in
proportion instead of stalling it. A short calibration times that against the ensemble on the
Fig. 4 CurvVAE and the sweep uses the faster (docs/benchmarks.md has both rates).
"""

from __future__ import annotations

import os
import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import torch

from curvvae.data.demos import DataError, DemoSet, Normaliser
from curvvae.evaluate import make_split, rmse, split_data
from curvvae.model import LatentModel
from curvvae.models import fused as fused_kernels
from curvvae.models.ensemble import train_ensemble
from curvvae.models.pca import PCA, PCAConfig
from curvvae.models.vae import VAE
from curvvae.sweep.grid import SweepConfig
from curvvae.train import train_vae

# --- the data ------------------------------------------------------------------------------------


@dataclass
class PoseData:
    normaliser: Normaliser
    train: np.ndarray  # (train_points, 7), normalised
    test: np.ndarray  # (rest, 7)
    names: tuple[str, ...]
    kinds: tuple[str, ...]
    scale_s: float  # s of the units the RMSEs are in
    project_scale_s: float  # s of the data set's own normaliser
    fingerprint: str


def pose_data(demos: DemoSet, cfg: SweepConfig) -> PoseData:
    if demos.dim != 7 or demos.quat_slice is None:
        raise DataError(f"the Fig. 4 sweep needs 7-D fork poses (xyz + quaternion), got kinds {demos.kinds}")
    if cfg.units == "paper":
        norm = Normaliser.fit(demos.poses, demos.kinds, demos.normaliser.quat_ratio, reference="all")
    else:
        norm = demos.normaliser
    split = make_split(demos, "pose", seed=cfg.split_seed, train_points=cfg.train_points)
    x = norm.forward(demos.poses)
    pos = [i for i, k in enumerate(demos.kinds) if k == "position"]
    return PoseData(norm, split_data(x, split, "train"), split_data(x, split, "test"), demos.names, demos.kinds,
                    float(norm.scale[pos[0]]), float(demos.normaliser.scale[pos[0]]), demos.fingerprint())


# --- the device and the trainer ------------------------------------------------------------------


def resolve_device(cfg: SweepConfig) -> str:
    if cfg.device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but torch sees no CUDA device (this torch: "
                         f"{torch.__version__}); use --device cpu or auto")
    return cfg.device


def _group_size(cfg: SweepConfig, device: str) -> int:
    return cfg.group_size or (512 if device == "cuda" else 16)


def calibrate(cfg: SweepConfig, data: PoseData, device: str, pool: WorkerPool | None, batches: int = 12) -> dict:
    """ms per model-batch of the ensemble and of the single-model trainers as the sweep would run them.

    On the Fig. 4 CurvVAE (gamma > 0, the slow case): the ensemble in this process; the
    single-model trainer once per worker process at the same time (the pool's throughput), or in
    this process when there is no pool. Each is warmed up first (kernel build, caches, allocator).
    """
    row = dict(beta=cfg.curvvae_beta, gamma=1e-3, lr=cfg.lrs[0] if cfg.lrs else 1e-4, seed=0)
    mc = cfg.vae_config(row)
    k = max(2, min(_group_size(cfg, device), 8))

    def tc(n):
        return replace(cfg.train_config(row), batches=n, log_every=n)

    if pool is not None:
        seq_s = max(pool.map(_timed_training, [(mc, tc(3), tc(batches))] * pool.workers)) / (batches * pool.workers)
    else:
        seq_s = _timed_training((mc, tc(3), tc(batches)), data.train) / batches
    train_ensemble([(mc, tc(2))] * k, data.train, device=device)
    t0 = time.perf_counter()
    train_ensemble([(mc, tc(batches))] * k, data.train, device=device)
    ens_s = (time.perf_counter() - t0) / (batches * k)
    return {"sequential_ms_per_model_batch": 1000 * seq_s, "ensemble_ms_per_model_batch": 1000 * ens_s,
            "ensemble_members": k, "workers": pool.workers if pool else 1, "batches": batches,
            "fused_kernels": fused_kernels.variant(), "chosen": "ensemble" if ens_s < seq_s else "sequential"}


def _timed_training(job, train_data: np.ndarray | None = None) -> float:
    """Seconds for the second of two train_vae runs (the first warms up); in a worker, on its data."""
    mc, warm, timed = job
    x = _WORKER["data"].train if train_data is None else train_data
    train_vae(mc, warm, x, None, progress=False)
    if train_data is None:  # in a worker: all of them time at once (a waiting worker takes no other job)
        _WORKER["started"].wait(timeout=300)
    t0 = time.perf_counter()
    train_vae(mc, timed, x, None, progress=False)
    return time.perf_counter() - t0


@contextmanager
def trainer_for(cfg: SweepConfig, data: PoseData, device: str, vae_todo: list[dict]):
    """Yields (trainer, worker pool or None, calibration or None) for the rows still to train."""
    trainer = cfg.trainer
    if trainer == "auto" and device == "cuda":
        trainer = "ensemble"
    workers = min(cfg.workers or len(os.sched_getaffinity(0)), max(len(vae_todo), 1))
    pool = None
    calibration = None
    try:
        if vae_todo and device == "cpu" and trainer != "ensemble" and workers > 1:
            pool = WorkerPool(workers, cfg, data)
        if vae_todo and trainer == "auto":
            calibration = calibrate(cfg, data, device, pool)
            trainer = calibration["chosen"]
            if trainer == "ensemble" and pool is not None:
                pool.close()
                pool = None
        yield trainer, pool, calibration
    except BaseException:  # an error or Ctrl-C: the rows written so far stay; nothing keeps running
        if pool is not None:
            pool.close(abort=True)
            pool = None
        raise
    finally:
        if pool is not None:
            pool.close()


# --- worker processes: one model at a time per core -------------------------------------------------

_WORKER: dict = {}  # in a worker process: the sweep config and the data, sent once at start-up


def _worker_init(cores, started, cfg: SweepConfig, data: PoseData) -> None:
    # One core per worker and one thread per model: the fused trainer then never waits on another
    # thread (its workers spin between phases, which a busy or shared core turns into stalls).
    core = cores.get()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    # Ctrl-C reaches the whole process group; the parent handles it (and ends the workers)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    _WORKER.update(cfg=cfg, data=data, started=started)


def _worker_started(_) -> int:
    _WORKER["started"].wait(timeout=300)  # returns once every worker holds one of these tasks
    return os.getpid()


def _worker_row(row: dict) -> dict:
    cfg, data = _WORKER["cfg"], _WORKER["data"]
    return _train_row(cfg, row, data)


class WorkerPool:
    """`workers` spawned processes, each pinned to its own core of this process's affinity set."""

    def __init__(self, workers: int, cfg: SweepConfig, data: PoseData):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("spawn")  # fork after torch/OpenMP start-up can deadlock
        cores = ctx.Queue()
        for c in sorted(os.sched_getaffinity(0))[:workers]:
            cores.put(c)
        self.workers = workers
        self._pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                         initargs=(cores, ctx.Barrier(workers), cfg, data))
        # start every worker now and wait until all are up: then each has taken its core, and
        # none is still starting when the pool is torn down
        pids = set(self.map(_worker_started, range(workers)))
        if len(pids) != workers:
            self.close(abort=True)
            raise RuntimeError(f"worker pool: {len(pids)} of {workers} worker processes started")

    def map(self, fn, items):
        return list(self._pool.map(fn, items))

    def submit(self, fn, item):
        return self._pool.submit(fn, item)

    def close(self, abort: bool = False) -> None:
        """Wait for the workers to exit; abort: cancel what is queued and end the running models now."""
        if abort:
            # concurrent.futures offers no way to stop a running task before Python 3.14
            # (terminate_workers); the processes themselves are ours to end
            procs = list((getattr(self._pool, "_processes", None) or {}).values())
            for p in procs:
                p.terminate()
            for p in procs:
                p.join(timeout=5)
            self._pool.shutdown(wait=False, cancel_futures=True)
            return
        self._pool.shutdown(wait=True, cancel_futures=True)


# --- the rows -------------------------------------------------------------------------------------


def _evaluate(family: str, net, data: PoseData) -> tuple[float, float]:
    model = LatentModel(family=family, net=net, normaliser=data.normaliser, names=data.names, kinds=data.kinds)
    return rmse(model, data.train), rmse(model, data.test)


def _vae_row(row: dict, result, data: PoseData, units: str, trainer: str) -> dict:
    out = dict(row, units=units, trainer=trainer)
    if isinstance(result, Exception):
        return dict(out, status="diverged", note=str(result)[:200])
    tr, te = _evaluate(row["family"], result.model, data)
    return dict(out, status="ok", train_rmse=tr, test_rmse=te, seconds=result.seconds,
                final_recon=result.final["recon"], final_kl=result.final["kl"],
                final_curvature=result.final["curvature"])


def _train_row(cfg: SweepConfig, row: dict, data: PoseData) -> dict:
    trainer = "fused" if fused_kernels.supports(VAE(cfg.vae_config(row))) else "autograd"
    try:
        result = train_vae(cfg.vae_config(row), cfg.train_config(row), data.train, None, progress=False)
    except FloatingPointError as e:
        result = e
    return _vae_row(row, result, data, cfg.units, trainer)


def _train_sequential(cfg: SweepConfig, rows: list[dict], data: PoseData, pool: WorkerPool | None, emit) -> None:
    if pool is None:
        for row in rows:
            emit(_train_row(cfg, row, data))
        return
    from concurrent.futures import as_completed

    # CurvVAEs first: they take about twice as long, so the short beta-VAEs fill the cores at the end
    futures = [pool.submit(_worker_row, row) for row in sorted(rows, key=lambda r: r["family"] != "curvvae")]
    for f in as_completed(futures):
        emit(f.result())


def _train_ensembles(cfg: SweepConfig, rows: list[dict], data: PoseData, device: str, emit) -> None:
    size = _group_size(cfg, device)
    # one family per group: a group with no CurvVAE member skips the curvature draws altogether
    for family in ("betavae", "curvvae"):
        todo = [r for r in rows if r["family"] == family]
        for lo in range(0, len(todo), size):
            group = todo[lo:lo + size]
            members = [(cfg.vae_config(r), cfg.train_config(r)) for r in group]
            for row, result in zip(group, train_ensemble(members, data.train, device=device)):
                emit(_vae_row(row, result, data, cfg.units, f"ensemble-{device}"))


def train_missing(cfg: SweepConfig, data: PoseData, todo: list[dict], trainer: str, device: str,
                  pool: WorkerPool | None, emit) -> None:
    """Trains every row of `todo` with the trainer chosen, calling emit(row) as each finishes."""
    for row in todo:  # PCA first: it takes milliseconds and gives the reference line at once
        if row["family"] == "pca":
            start = time.perf_counter()
            net = PCA.fit(PCAConfig(data_dim=7, latent_dim=row["latent_dim"], time_input=False), data.train)
            tr, te = _evaluate("pca", net, data)
            emit(dict(row, status="ok", train_rmse=tr, test_rmse=te, units=cfg.units, trainer="pca",
                      seconds=time.perf_counter() - start))
    vae_todo = [r for r in todo if r["family"] != "pca"]
    if not vae_todo:
        return
    if trainer == "ensemble":
        _train_ensembles(cfg, vae_todo, data, device, emit)
    else:
        _train_sequential(cfg, vae_todo, data, pool, emit)
