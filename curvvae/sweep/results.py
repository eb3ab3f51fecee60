"""What a sweep folder holds: the rows' CSV (read back, appended row by row) and the summary."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np

from curvvae.data.demos import DataError

CSV_NAME, SETTINGS_NAME, SUMMARY_NAME, FIGURE_NAME = "rows.csv", "sweep.json", "summary.json", "fig4.png"
FIELDS = ("family", "latent_dim", "beta", "gamma", "lr", "seed", "batches", "status", "train_rmse", "test_rmse",
          "units", "trainer", "seconds", "final_recon", "final_kl", "final_curvature", "note")
KEY_FIELDS = ("family", "latent_dim", "beta", "gamma", "lr", "seed", "batches")

# The paper's Fig. 4 values, in the normalised units of the authors' real data: PCA's train and
# test RMSE per latent dimension (0-3) and the test RMSE of the best beta-VAE and the best CurvVAE.
# Every summary carries them; docs/paper.md lists them (Experiment 1), docs/reproduction.md sets them
# beside this project's results.
PAPER_RESULTS = {"pca_test": {0: 0.228, 1: 0.142, 2: 0.103, 3: 0.0726},
                 "pca_train": {0: 0.218, 1: 0.139, 2: 0.102, 3: 0.0727},
                 "best_betavae_test": 0.074, "best_curvvae_test": 0.067}


def row_key(row: dict) -> tuple:
    return tuple(row[k] for k in KEY_FIELDS)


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
