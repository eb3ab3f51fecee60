"""`run_sweep`: one sweep into one folder, resumable; writes only inside that folder.

It trains the planned rows the folder's CSV lacks, appending each row as it finishes (an
interrupted sweep resumes where it stopped), then writes the settings, the summary and Fig. 4.
A folder's rows all come from the same settings and data: other ones are refused.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from curvvae.data.demos import DataError, DemoSet
from curvvae.sweep.figure import fig4_sweep
from curvvae.sweep.grid import SweepConfig, plan
from curvvae.sweep.results import (CSV_NAME, FIELDS, FIGURE_NAME, SETTINGS_NAME, SUMMARY_NAME, RowWriter, read_rows,
                                   row_key, summarise)
from curvvae.sweep.training import pose_data, resolve_device, train_missing, trainer_for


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
    with trainer_for(cfg, data, device, [r for r in todo if r["family"] != "pca"]) as (trainer, pool, calibration):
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
            train_missing(cfg, data, todo, trainer, device, pool, emit)
        finally:
            writer.close()
    rows = [existing[row_key(r)] for r in planned]
    run = SweepRun(rows=rows, trained=done, skipped=len(planned) - len(todo), trainer=trainer, device=device,
                   calibration=calibration, seconds=time.perf_counter() - t0)
    run.summary = summarise(rows, data.scale_s, data.project_scale_s)
    run.summary.update(trained=run.trained, skipped=run.skipped, trainer=trainer, device=device,
                       seconds=run.seconds, calibration=calibration)
    (out / SUMMARY_NAME).write_text(json.dumps(run.summary, indent=2) + "\n")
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
