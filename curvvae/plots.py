"""Figures a person looks at: the pipeline summary and the latent sweep of Fig. 5 (PNG, headless matplotlib)."""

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


def latent_sweep(model: LatentModel, path: Path, latent_range: float = 3.0, steps: int = 7,
                 rotations: list | None = None, prong_axis_fork: np.ndarray | None = None) -> Path:
    """Fig. 5: the fork's start pose as each latent is swept, one 3-D panel per latent.

    Latent i runs over mean_i +- latent_range (others held at the training latents' mean); each value
    draws a fork glyph (handle, cross bar, prongs spread along the prong line) in its decoded start
    orientation. Glyphs stand side by side along y so the orientations can be compared; the decoded
    start positions are not drawn. `rotations` (interpret.latent_rotations) titles each panel.
    """
    from curvvae import fork

    if not (np.isfinite(latent_range) and latent_range > 0):
        raise ValueError(f"latent range: expected a positive number of latent units, got {latent_range!r}")
    if not 2 <= steps <= 15:
        raise ValueError(f"steps: expected 2..15 glyphs per panel, got {steps}")
    L = model.latent_dim
    if L < 1:
        raise ValueError(f"model {model.family!r} has no latents to sweep")
    plt = _pyplot()
    mean, _ = fork.latent_gaussian(model)
    axis = fork.model_prong_axis(model) if prong_axis_fork is None else fork.check_axis(prong_axis_fork)
    offsets = np.linspace(-latent_range, latent_range, steps)
    z = np.repeat(mean[None], L * steps, axis=0)  # (L * steps, L): block i sweeps latent i
    for i in range(L):
        z[i * steps:(i + 1) * steps, i] += offsets
    quats = fork.start_quats(model, z)
    colours = plt.cm.coolwarm(np.linspace(0, 1, steps))
    spacing = 0.07  # m between glyphs
    fig = plt.figure(figsize=(5.2 * L, 4.4))
    for i in range(L):
        ax = fig.add_subplot(1, L, i + 1, projection="3d")
        for j in range(steps):
            tip = np.array([0.0, (j - (steps - 1) / 2) * spacing, 0.0])
            for seg in fork.fork_glyph(quats[i * steps + j], tip, axis):
                ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color=colours[j], lw=1.6)
        # equal scale on every axis, boxed tightly around the glyphs (a handle reaches 0.15 m from its tip)
        half_y = spacing * (steps - 1) / 2 + 0.04
        ax.set_xlim(-0.16, 0.16)
        ax.set_ylim(-half_y, half_y)
        ax.set_zlim(-0.01, 0.16)
        ax.set_box_aspect((0.32, 2 * half_y, 0.17))
        ax.set_xlabel("x fwd (m)", fontsize=7)
        ax.set_ylabel("y left (m)", fontsize=7)
        ax.set_zlabel("z up (m)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.view_init(elev=20, azim=-35)
        title = f"latent {i + 1}: {mean[i] - latent_range:+.2f} (blue) .. {mean[i] + latent_range:+.2f} (red)"
        if rotations is not None:
            r = rotations[i]
            title += (f"\nrotates {r.angle_deg:.0f} deg over +-{r.delta:g} about "
                      f"[{r.axis[0]:+.2f} {r.axis[1]:+.2f} {r.axis[2]:+.2f}] (~{r.nearest_axis})")
        ax.set_title(title, fontsize=8)
    fig.suptitle(f"{model.family}: fork start pose as each latent is swept (others at the training mean)",
                 fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
