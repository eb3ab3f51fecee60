"""Fig. 4 of the paper: does curvature regularisation beat beta-VAE and PCA? The pose-model sweep.

  SweepConfig    the grids and the budget; SweepConfig() is the default budget (84 VAEs + 4 PCA:
                 17 min measured on the project's 2-core CPU while other work shared it, see
                 docs/reproduction.md), SweepConfig.paper() the authors' full one
  plan           one row per model the config asks for
  run_sweep      trains every planned row the folder's CSV does not hold yet, appending each
                 row as it finishes (an interrupted sweep resumes where it stopped)
  summarise      best CurvVAE, best beta-VAE and PCA 3-D test RMSE, each with its spread over seeds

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
Fig. 4 CurvVAE and the sweep uses the faster (docs/benchmarks.md has both rates). Writes only
inside the output folder.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from curvvae.data.demos import DataError, DemoSet, Normaliser
from curvvae.evaluate import make_split, rmse, split_data
from curvvae.model import LatentModel
from curvvae.models import fused as fused_kernels
from curvvae.models.ensemble import train_ensemble
from curvvae.models.pca import PCA, PCAConfig
from curvvae.models.vae import VAE, VAEConfig
from curvvae.train import TrainConfig, train_vae

# The authors' Fig. 4 grids (notebook "Pre-calculations Required for Figure 4"). Their beta list has
# 13 entries, 1e-5 twice; the sweep keeps the 12 distinct values (the repeat only added seeds).
PAPER_BETAS = (1e-5, 1e-4, 1e-3, 2e-3, 3e-3, 5e-3, 7e-3, 1e-2, 2e-2, 4e-2, 0.1, 1.0)
PAPER_GAMMAS = (1e-5, 5e-5, 1e-4, 2e-4, 3e-4, 5e-4, 7e-4, 8e-4, 9e-4, 1e-3, 2e-3, 4e-3, 1e-2, 0.1, 1.0, 10.0)
PAPER_LRS = (1e-5, 5e-5, 1e-4)
PAPER_BATCHES = 24_000  # 2,400 calls x 10 batches of 256 in the notebook
PAPER_SEEDS = 10
# Fig. 4's numbers (shared/reference/paper_results.md), normalised units of the real data.
PAPER_RESULTS = {"pca_test": {0: 0.228, 1: 0.142, 2: 0.103, 3: 0.0726},
                 "pca_train": {0: 0.218, 1: 0.139, 2: 0.102, 3: 0.0727},
                 "best_betavae_test": 0.074, "best_curvvae_test": 0.067}

CSV_NAME, SETTINGS_NAME, SUMMARY_NAME, FIGURE_NAME = "rows.csv", "sweep.json", "summary.json", "fig4.png"
FIELDS = ("family", "latent_dim", "beta", "gamma", "lr", "seed", "batches", "status", "train_rmse", "test_rmse",
          "units", "trainer", "seconds", "final_recon", "final_kl", "final_curvature", "note")
KEY_FIELDS = ("family", "latent_dim", "beta", "gamma", "lr", "seed", "batches")
FAMILIES = ("betavae", "curvvae", "pca")


@dataclass
class SweepConfig:
    """What to train. The defaults are the default budget: both of the paper's grids, one of its
    learning rates, 3 seeds, a quarter of its batches."""

    batches: int = 6000  # per model; paper 24,000 (CurvVAE's test RMSE has levelled off by 6,000 at lr 1e-4)
    seeds: int = 3  # seeds 0 .. seeds-1 per grid point; paper 10
    betas: tuple[float, ...] = PAPER_BETAS  # beta-VAE grid (gamma = 0)
    gammas: tuple[float, ...] = PAPER_GAMMAS  # CurvVAE grid, at beta = curvvae_beta
    lrs: tuple[float, ...] = (1e-4,)  # subset of PAPER_LRS; paper: all three
    curvvae_beta: float = 1e-5
    pca_dims: tuple[int, ...] = (0, 1, 2, 3)
    latent_dim: int = 3
    hidden: int = 1000
    batch_size: int = 256
    curv_samples: int = 512
    curv_step: float = 0.5  # the Fig. 4 notebook's epsilon_scale, fixed
    curv_step_jitter: tuple[float, float] = (1.0, 1.0)
    train_points: int = 200
    split_seed: int = 1  # the notebook's np.random.seed(1) (its generator differs: another 200 points)
    units: str = "paper"  # "paper" | "project" (see the module docstring)
    trainer: str = "auto"  # "auto" | "ensemble" | "sequential"
    device: str = "auto"  # "auto" (cuda when torch sees one) | "cpu" | "cuda"
    group_size: int = 0  # ensemble members per group; 0: 512 on a GPU, 16 on a CPU
    workers: int = 0  # single-model trainer processes on a CPU, one core each; 0: one per core
    log_every: int = 100

    def __post_init__(self) -> None:
        for name in ("betas", "gammas", "lrs", "pca_dims", "curv_step_jitter"):
            setattr(self, name, tuple(getattr(self, name)))
        self.pca_dims = tuple(int(d) for d in self.pca_dims)
        checks = [
            (self.batches >= 1, f"batches must be >= 1, got {self.batches}"),
            (self.seeds >= 1, f"seeds must be >= 1, got {self.seeds}"),
            (all(math.isfinite(b) and b >= 0 for b in self.betas), f"betas must be finite and >= 0, got {self.betas}"),
            (all(math.isfinite(g) and g > 0 for g in self.gammas),
             f"gammas must be finite and > 0 (gamma = 0 is the beta-VAE grid), got {self.gammas}"),
            (all(math.isfinite(lr) and lr > 0 for lr in self.lrs), f"learning rates must be > 0, got {self.lrs}"),
            (bool(self.betas or self.gammas or self.pca_dims), "nothing to sweep: no betas, gammas or PCA dims"),
            (not (self.betas or self.gammas) or bool(self.lrs), "VAE rows need at least one learning rate"),
            (math.isfinite(self.curvvae_beta) and self.curvvae_beta >= 0,
             f"curvvae_beta must be >= 0, got {self.curvvae_beta}"),
            (all(0 <= d <= 7 for d in self.pca_dims), f"PCA dims must be in 0..7, got {self.pca_dims}"),
            (self.latent_dim >= 1 and self.hidden >= 1, "latent_dim and hidden must be >= 1"),
            (self.train_points >= 2, f"train_points must be >= 2, got {self.train_points}"),
            (self.units in ("paper", "project"), f"units must be 'paper' or 'project', got {self.units!r}"),
            (self.trainer in ("auto", "ensemble", "sequential"),
             f"trainer must be auto, ensemble or sequential, got {self.trainer!r}"),
            (self.device in ("auto", "cpu", "cuda"), f"device must be auto, cpu or cuda, got {self.device!r}"),
            (self.group_size >= 0, f"group_size must be >= 0, got {self.group_size}"),
            (self.workers >= 0, f"workers must be >= 0, got {self.workers}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        VAEConfig(**self._vae_kwargs(self.curvvae_beta, 1e-3))  # validates the VAE settings once

    @classmethod
    def paper(cls, **overrides) -> "SweepConfig":
        """The authors' full budget: 24,000 batches, 10 seeds, both grids, three learning rates."""
        return cls(**{"batches": PAPER_BATCHES, "seeds": PAPER_SEEDS, "lrs": PAPER_LRS, **overrides})

    def _vae_kwargs(self, beta: float, gamma: float) -> dict:
        return dict(data_dim=7, latent_dim=self.latent_dim, hidden=(self.hidden,), time_input=False, beta=beta,
                    gamma=gamma, curv_samples=self.curv_samples, curv_step=self.curv_step,
                    curv_step_jitter=self.curv_step_jitter)

    def vae_config(self, row: dict) -> VAEConfig:
        return VAEConfig(**self._vae_kwargs(row["beta"], row["gamma"]))

    def train_config(self, row: dict) -> TrainConfig:
        return TrainConfig(batches=self.batches, batch_size=self.batch_size, lr=row["lr"], seed=row["seed"],
                           log_every=min(self.log_every, self.batches))

    def settings(self) -> dict:
        """What a row's numbers depend on besides its key; a folder's rows must all share these."""
        return {k: v for k, v in self.to_dict().items() if k in (
            "latent_dim", "hidden", "batch_size", "curv_samples", "curv_step", "curv_step_jitter", "train_points",
            "split_seed", "units")}

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d


def plan(cfg: SweepConfig) -> list[dict]:
    """Every model the config asks for, as CSV-key dicts: beta-VAE, then CurvVAE, then PCA."""
    rows = []
    for lr in cfg.lrs:
        for seed in range(cfg.seeds):
            rows += [dict(family="betavae", latent_dim=cfg.latent_dim, beta=b, gamma=0.0, lr=lr, seed=seed,
                          batches=cfg.batches) for b in cfg.betas]
            rows += [dict(family="curvvae", latent_dim=cfg.latent_dim, beta=cfg.curvvae_beta, gamma=g, lr=lr,
                          seed=seed, batches=cfg.batches) for g in cfg.gammas]
    rows += [dict(family="pca", latent_dim=d, beta=None, gamma=None, lr=None, seed=None, batches=None)
             for d in cfg.pca_dims]
    return rows


def row_key(row: dict) -> tuple:
    return tuple(row[k] for k in KEY_FIELDS)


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


# --- the CSV --------------------------------------------------------------------------------------


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _parse(name: str, text: str):
    if text == "":
        return None
    if name in ("latent_dim", "seed", "batches"):
        return int(text)
    if name in ("family", "status", "units", "trainer", "note"):
        return text
    return float(text)


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or tuple(reader.fieldnames) != FIELDS:
            raise DataError(f"{path}: not a sweep CSV (columns {reader.fieldnames}, expected {list(FIELDS)})")
        try:
            return [{k: _parse(k, r[k]) for k in FIELDS} for r in reader]
        except (TypeError, ValueError) as e:
            raise DataError(f"{path}: malformed row ({e})") from None


class RowWriter:
    """Appends whole rows and flushes each one, so a killed sweep leaves only complete rows behind."""

    def __init__(self, path: Path):
        new = not path.exists() or path.stat().st_size == 0
        self._f = open(path, "a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=FIELDS)
        if new:
            self._w.writeheader()
            self._f.flush()

    def write(self, row: dict) -> None:
        self._w.writerow({k: _cell(row.get(k)) for k in FIELDS})
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


# --- training -------------------------------------------------------------------------------------


def resolve_device(cfg: SweepConfig) -> str:
    if cfg.device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but torch sees no CUDA device (this torch: "
                         f"{torch.__version__}); use --device cpu or auto")
    return cfg.device


def _group_size(cfg: SweepConfig, device: str) -> int:
    return cfg.group_size or (512 if device == "cuda" else 16)


def calibrate(cfg: SweepConfig, data: PoseData, device: str, pool: "WorkerPool | None", batches: int = 12) -> dict:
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


@dataclass
class SweepRun:
    rows: list[dict]  # every planned row, from the CSV (old and new)
    trained: int  # rows trained in this call
    skipped: int  # planned rows the CSV already held
    trainer: str
    device: str
    calibration: dict | None
    seconds: float
    summary: dict = field(default_factory=dict)


def run_sweep(demos: DemoSet, cfg: SweepConfig, out_dir: str | Path, progress=None) -> SweepRun:
    """Train what the folder lacks, write the summary and the figure. progress(done, total, row) per row."""
    out = Path(out_dir)
    data = pose_data(demos, cfg)
    settings = {**cfg.settings(), "data_fingerprint": data.fingerprint}
    _check_settings(out / SETTINGS_NAME, settings)
    device = resolve_device(cfg)
    out.mkdir(parents=True, exist_ok=True)
    existing = {row_key(r): r for r in read_rows(out / CSV_NAME)}
    planned = plan(cfg)
    todo = [r for r in planned if row_key(r) not in existing]
    t0 = time.perf_counter()
    with _trainer(cfg, data, device, [r for r in todo if r["family"] != "pca"]) as (trainer, pool, calibration):
        (out / SETTINGS_NAME).write_text(json.dumps({
            "settings": settings, "config": cfg.to_dict(), "device": device, "trainer": trainer,
            "workers": pool.workers if pool else 1, "calibration": calibration, "scale_s": data.scale_s,
            "project_scale_s": data.project_scale_s, "rmse_to_project_units": data.project_scale_s / data.scale_s,
            "n_train": len(data.train), "n_test": len(data.test)}, indent=2) + "\n")
        writer = RowWriter(out / CSV_NAME)
        done = 0

        def emit(row: dict) -> None:
            nonlocal done
            row = {k: row.get(k) for k in FIELDS}  # the same fields, whether trained now or read back
            writer.write(row)
            existing[row_key(row)] = row
            done += 1
            if progress is not None:
                progress(done, len(todo), row)

        try:
            _train_missing(cfg, data, todo, trainer, device, pool, emit)
        finally:
            writer.close()
    rows = [existing[row_key(r)] for r in planned]
    run = SweepRun(rows=rows, trained=done, skipped=len(planned) - len(todo), trainer=trainer, device=device,
                   calibration=calibration, seconds=time.perf_counter() - t0)
    run.summary = summarise(rows, data.scale_s, data.project_scale_s)
    run.summary.update(trained=run.trained, skipped=run.skipped, trainer=trainer, device=device,
                       seconds=run.seconds, calibration=calibration)
    (out / SUMMARY_NAME).write_text(json.dumps(run.summary, indent=2) + "\n")
    from curvvae.plots import fig4_sweep

    fig4_sweep(rows, run.summary, out / FIGURE_NAME)
    return run


def _check_settings(path: Path, settings: dict) -> None:
    """A folder's rows only mean one thing: refuse to add rows made under other settings."""
    if not path.exists():
        return
    try:
        old = json.loads(path.read_text()).get("settings", {})
    except (json.JSONDecodeError, AttributeError) as e:
        raise DataError(f"{path}: not a sweep settings file ({e})") from None
    diff = [f"{k}: {old.get(k)!r} there, {v!r} now" for k, v in settings.items() if old.get(k) != v]
    if diff:
        raise ValueError(f"{path.parent} holds a sweep made with other settings ({'; '.join(diff)}); "
                         "use another --out folder")


@contextmanager
def _trainer(cfg: SweepConfig, data: PoseData, device: str, vae_todo: list[dict]):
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


def _train_missing(cfg: SweepConfig, data: PoseData, todo: list[dict], trainer: str, device: str,
                   pool: WorkerPool | None, emit) -> None:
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


# --- the summary ----------------------------------------------------------------------------------


def _stats(values: list[float]) -> dict:
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if len(a) > 1 else 0.0,
            "min": float(a.min()), "max": float(a.max()), "n": int(len(a))}


def grid_points(rows: list[dict], family: str) -> list[dict]:
    """One entry per (beta, gamma, lr) of a family: its train/test RMSE statistics over the ok seeds."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["family"] == family:
            groups.setdefault((r["beta"], r["gamma"], r["lr"]), []).append(r)
    points = []
    for (beta, gamma, lr), rs in groups.items():
        ok = [r for r in rs if r["status"] == "ok"]
        point = {"beta": beta, "gamma": gamma, "lr": lr, "seeds": len(rs), "diverged": len(rs) - len(ok)}
        if ok:
            point["test"] = _stats([r["test_rmse"] for r in ok])
            point["train"] = _stats([r["train_rmse"] for r in ok])
        points.append(point)
    return points


def summarise(rows: list[dict], scale_s: float = 1.0, project_scale_s: float = 1.0) -> dict:
    """Best CurvVAE and beta-VAE grid point (lowest mean test RMSE over seeds), PCA per dimension."""
    summary: dict = {"units": rows[0]["units"] if rows else None, "scale_s": scale_s,
                     "rmse_to_project_units": project_scale_s / scale_s, "paper": PAPER_RESULTS}
    for family in ("curvvae", "betavae"):
        points = [p for p in grid_points(rows, family) if "test" in p]
        models = [r for r in rows if r["family"] == family]
        summary[family] = {"models": len(models), "diverged": sum(r["status"] != "ok" for r in models)}
        if points:
            best = min(points, key=lambda p: p["test"]["mean"])
            single = min((r for r in models if r["status"] == "ok"), key=lambda r: r["test_rmse"])
            summary[family].update(best=best, best_single_model={k: single[k] for k in ("beta", "gamma", "lr", "seed",
                                                                                         "train_rmse", "test_rmse")})
    pca = {r["latent_dim"]: r for r in rows if r["family"] == "pca" and r["status"] == "ok"}
    summary["pca"] = {str(d): {"train_rmse": r["train_rmse"], "test_rmse": r["test_rmse"]}
                      for d, r in sorted(pca.items())}
    if 3 in pca:
        ref = pca[3]["test_rmse"]
        for family in ("curvvae", "betavae"):
            if "best" in summary[family]:
                summary[family]["vs_pca3_percent"] = 100.0 * (summary[family]["best"]["test"]["mean"] / ref - 1.0)
    if "best" in summary["curvvae"] and "best" in summary["betavae"]:
        c, b = summary["curvvae"]["best"]["test"], summary["betavae"]["best"]["test"]
        summary["curvvae_beats_betavae"] = c["mean"] < b["mean"]
        # the gap in units of the two seed spreads (a Welch-style t); None when a spread is unknown
        se = math.sqrt(c["std"] ** 2 / c["n"] + b["std"] ** 2 / b["n"]) if c["n"] > 1 and b["n"] > 1 else None
        summary["curvvae_vs_betavae_t"] = (b["mean"] - c["mean"]) / se if se else None
    return summary
