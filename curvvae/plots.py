"""Figures a person looks at: the pipeline summary (PNG, headless matplotlib)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from curvvae.data.demos import DemoSet
from curvvae.model import LatentModel


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def pipeline_summary(demos: DemoSet, models: dict[str, tuple[LatentModel, dict, dict]], path: Path) -> Path:
    """Demonstrations vs decoded latent sweeps, RMSE per model, and the CurvVAE loss curve.

    models: family -> (model, metrics, loss curve).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.0))

    ax = axes[0]
    pos = demos.poses[..., :3] * 100  # cm
    for p in pos:
        ax.plot(p[:, 0], p[:, 2], color="0.8", lw=0.6)
    if "curvvae" in models:
        m = models["curvvae"][0]
        stats = m.meta.get("latent_stats", {})
        std = np.asarray(stats.get("std", [1.0] * m.latent_dim))
        colours = plt.cm.viridis(np.linspace(0, 1, 5))
        for c, k in zip(colours, np.linspace(-2, 2, 5)):
            z = np.zeros((1, m.latent_dim))
            z[0, 0] = k * std[0]
            traj = m.decode(z)[0, :, :3] * 100
            ax.plot(traj[:, 0], traj[:, 2], color=c, lw=2, label=f"z1 = {z[0, 0]:+.2f}")
        ax.legend(fontsize=7, loc="upper right")
    ax.set_xlabel("x (cm, forward)")
    ax.set_ylabel("z (cm, up)")
    ax.set_title(f"{len(demos.ids)} clean demonstrations (grey)\nand CurvVAE decodes along latent 1")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)

    ax = axes[1]
    names = list(models)
    train = [models[n][1]["train_rmse"] or 0.0 for n in names]
    test = [models[n][1]["test_rmse"] or 0.0 for n in names]
    x = np.arange(len(names))
    ax.bar(x - 0.2, train, 0.4, label="train")
    ax.bar(x + 0.2, test, 0.4, label="test")
    ax.set_xticks(x, names)
    ax.set_ylabel("RMSE (normalised units)")
    ax.set_title("reconstruction error, noiseless embedding")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")

    ax = axes[2]
    for name, (_, _, curve) in models.items():
        if curve and curve.get("batch"):
            ax.plot(curve["batch"], curve["recon"], label=f"{name} recon")
            if any(v > 0 for v in curve["curvature"]):
                ax.plot(curve["batch"], curve["curvature"], ls="--", label=f"{name} curvature")
    ax.set_yscale("log")
    ax.set_xlabel("batch")
    ax.set_title("training loss terms")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)

    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
