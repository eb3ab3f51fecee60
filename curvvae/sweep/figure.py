"""Fig. 4 of a sweep (PNG): every model's train and test RMSE, the grid curves, PCA and its 3-D line."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from curvvae.plots import pyplot
from curvvae.sweep.results import grid_points


def fig4_sweep(rows: list[dict], summary: dict, path: Path) -> Path:
    """Fig. 4: train vs test RMSE of every swept model, beta-VAE and CurvVAE curves, PCA 0-3, the PCA-3 line.

    Left: one dot per model; per learning rate, a line through the seed means of the grid points in
    grid order (beta rising for the beta-VAE, gamma rising for CurvVAE). Right: test RMSE against
    beta or gamma, seed mean with its min-max range. rows: the sweep's CSV rows.
    """
    plt = pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13.0, 5.2))
    colours = {"betavae": "tab:blue", "curvvae": "tab:red"}
    labels = {"betavae": "β-VAE (γ = 0)", "curvvae": "CurvVAE (β = {beta:g})"}
    lrs = sorted({r["lr"] for r in rows if r["family"] != "pca"})
    styles = dict(zip(lrs, ("-", "--", ":", "-.")))
    markers = dict(zip(lrs, ("o", "s", "^", "D")))
    for family in ("betavae", "curvvae"):
        ok = [r for r in rows if r["family"] == family and r["status"] == "ok"]
        if not ok:
            continue
        ax.scatter([r["train_rmse"] for r in ok], [r["test_rmse"] for r in ok], s=9, alpha=0.35,
                   color=colours[family], linewidths=0)
        hyper = "beta" if family == "betavae" else "gamma"
        for lr in lrs:
            pts = sorted((p for p in grid_points(rows, family) if p["lr"] == lr and "test" in p),
                         key=lambda p: p[hyper])
            if not pts:
                continue
            label = labels[family].format(beta=pts[0]["beta"]) + f", lr {lr:g}"
            ax.plot([p["train"]["mean"] for p in pts], [p["test"]["mean"] for p in pts], styles[lr],
                    marker=markers[lr], ms=3.5, color=colours[family], lw=1.2, label=label)
            x = [p[hyper] for p in pts]
            mean = np.array([p["test"]["mean"] for p in pts])
            lo = np.array([p["test"]["min"] for p in pts])
            hi = np.array([p["test"]["max"] for p in pts])
            bx.plot(x, mean, styles[lr], marker=markers[lr], ms=3.5, color=colours[family], lw=1.2,
                    label=f"{'β' if family == 'betavae' else 'γ'} sweep, lr {lr:g}")
            bx.fill_between(x, lo, hi, color=colours[family], alpha=0.12, lw=0)
    pca = summary.get("pca", {})
    for d, v in pca.items():
        ax.scatter([v["train_rmse"]], [v["test_rmse"]], marker="*", s=110, color="k", zorder=5)
        ax.annotate(f"PCA {d}-D", (v["train_rmse"], v["test_rmse"]), textcoords="offset points", xytext=(6, -3),
                    fontsize=8)
    if "3" in pca:
        for a in (ax, bx):
            a.axhline(pca["3"]["test_rmse"], color="k", ls="--", lw=0.9, label="PCA 3-D test RMSE")
    unit = ("normalised units, the authors' scaling" if summary.get("units") == "paper"
            else "normalised units, the data set's own scaling")
    ax.set_xscale("log")
    ax.set_xlabel(f"train RMSE ({unit})")
    ax.set_ylabel("test RMSE")
    ax.set_title("Fig. 4: train vs test RMSE, 3-D latents (dots: models; lines: seed means)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="best")
    ax.margins(x=0.08)
    bx.set_xscale("log")
    bx.set_xlabel("β (β-VAE) or γ (CurvVAE)")
    bx.set_ylabel("test RMSE")
    bx.set_title("test RMSE against the swept weight (line: seed mean; band: min..max over seeds)", fontsize=9)
    bx.grid(alpha=0.3, which="both")
    bx.legend(fontsize=7, loc="best")
    vals = [r["test_rmse"] for r in rows if r["status"] == "ok" and r["family"] != "pca"]
    if vals and "3" in pca:  # keep the interesting band readable; PCA 0-2 sit far above it
        top = max(float(np.percentile(vals, 98)), pca["3"]["test_rmse"]) * 1.15
        bx.set_ylim(min(min(vals), pca["3"]["test_rmse"]) * 0.9, top)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
