"""Figures a person looks at (PNG, headless matplotlib): the pipeline summary, Fig. 5's latent sweep, tilt coverage.

Fig. 4 belongs to the sweep that makes its numbers (curvvae.sweep.figure); it draws with `pyplot` here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from curvvae.data.demos import DemoSet
from curvvae.model import LatentModel


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (imported on first use: the library loads without it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def pipeline_summary(demos: DemoSet, models: dict[str, tuple[LatentModel, dict, dict]], path: Path) -> Path:
    """Demonstrations vs decoded latent sweeps, RMSE per model, and the CurvVAE loss curve.

    models: family -> (model, metrics, loss curve).
    """
    plt = pyplot()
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
    plt = pyplot()
    mean, _ = fork.latent_gaussian(model)
    axis = fork.PRONG_LINE_FORK if prong_axis_fork is None else fork.check_axis(prong_axis_fork)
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


def tilt_coverage(models: dict[str, LatentModel], reach: dict[str, list], path: Path, limit: float | None = None,
                  extent: float = 5.0, grid: int = 81) -> Path:
    """Which start tilts a model covers: how far out of its distribution each tilt lies, and tilt maps.

    Left: per model, the Mahalanobis distance (from the model's latent Gaussian) of the latent the
    search finds for each target tilt with the paper's criteria (tilt, approach direction, level prong
    line); `reach` from `interpret.tilt_reach`. Filled markers lie inside the paper's box |z_i| <= 3,
    hollow ones outside it; targets not reached are left out. Dashed: the out-of-distribution limit
    (default: the one the model server flags and the planner refuses beyond).
    Right: for the first model, the start tilt over each plane of two latents through its latent mean
    (the third held there), out to +-extent, with the +-3 box, contours at 30/45/60 deg and its stored
    tilt latents.
    """
    from curvvae import fork
    from curvvae.latent_search import OOD_MAHALANOBIS, stored_tilt_latents

    limit = OOD_MAHALANOBIS if limit is None else limit
    plt = pyplot()
    first_name, first = next(iter(models.items()))
    L = first.latent_dim
    pairs = [(i, j) for i in range(L) for j in range(i + 1, L)][:3]
    fig, axes = plt.subplots(1, 1 + len(pairs), figsize=(4.6 * (1 + len(pairs)), 4.2))
    ax = axes[0]
    for k, (name, results) in enumerate(reach.items()):
        ok = [r for r in results if r.reached]
        colour = f"C{k}"
        ax.plot([r.target_tilt_deg for r in ok], [r.mahalanobis for r in ok], "-", color=colour, lw=1.2,
                label=name)
        for r in ok:
            inside = max(abs(v) for v in r.latent) <= 3.0
            ax.plot(r.target_tilt_deg, r.mahalanobis, "o", color=colour, ms=5, mfc=colour if inside else "none")
    ax.axhline(limit, color="0.3", lw=0.9, ls="--", label=f"out-of-distribution limit {limit:g}")
    for t in (30, 45, 60):
        ax.axvline(t, color="0.6", lw=0.8, ls=":")
    ax.set_xlabel("target start tilt (deg off vertical)")
    ax.set_ylabel("Mahalanobis distance of its latent")
    ax.set_title("how far out of each model's distribution a tilt lies\n(filled: inside |z_i| <= 3)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    mean, _ = fork.latent_gaussian(first)
    stored = stored_tilt_latents(first)
    u = np.linspace(-extent, extent, grid)
    levels = np.arange(0, 91, 5)
    for ax, (i, j) in zip(axes[1:], pairs):
        z = np.repeat(mean[None], grid * grid, axis=0)
        z[:, i] = np.repeat(u, grid) + mean[i]
        z[:, j] = np.tile(u, grid) + mean[j]
        tilt = fork.tilt_deg(fork.start_quats(first, z)).reshape(grid, grid)  # [i index, j index]
        im = ax.contourf(u + mean[j], u + mean[i], tilt, levels=levels, cmap="viridis")
        cs = ax.contour(u + mean[j], u + mean[i], tilt, levels=[30, 45, 60], colors="w", linewidths=1.0)
        ax.clabel(cs, fmt="%d°", fontsize=7)
        ax.plot([-3, 3, 3, -3, -3], [-3, -3, 3, 3, -3], "r--", lw=1.0)
        for t, zt in stored.items():
            ax.plot(zt[j], zt[i], "r*", ms=9)
            ax.annotate(f"{t:g}°", (zt[j], zt[i]), textcoords="offset points", xytext=(4, 4), fontsize=7, color="r")
        others = [k for k in range(L) if k not in (i, j)]
        held = ", ".join(f"z{k + 1} = {mean[k]:+.2f}" for k in others)
        ax.set_xlabel(f"z{j + 1}")
        ax.set_ylabel(f"z{i + 1}")
        ax.set_title(f"{first_name}: start tilt ({held})", fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.85, label="deg off vertical")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
