"""Figures for the Dubins ground truth and datasets (matplotlib, Agg backend)."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from unisafe_jax.envs.dubins import margin_fn  # noqa: E402

THETAS = (0.0, math.pi / 6, math.pi / 3, math.pi / 2)
THETA_LABELS = ("0", "π/6", "π/3", "π/2")


def _slice(gt, theta: float, n: int = 201):
    xs = np.linspace(float(gt.x[0]), float(gt.x[-1]), n)
    ys = np.linspace(float(gt.y[0]), float(gt.y[-1]), n)
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    S = np.stack([X, Y, np.full_like(X, theta)], -1).astype(np.float32)
    return xs, ys, S, np.asarray(gt.value(jnp.asarray(S)))


def _outline(ax, gt, S, xs, ys):
    lf = np.asarray(margin_fn(gt.failure, gt.config)(jnp.asarray(S)))
    ax.contour(xs, ys, lf, levels=[0.0], colors="k", linewidths=1.5, linestyles="--")
    b = gt.config.box
    ax.plot([-b, b, b, -b, -b], [-b, -b, b, b, -b], color="0.4", lw=0.8)


def plot_value_slices(gt, path: Path, title: str = "") -> Path:
    """V(x, y, θ) at θ ∈ {0, π/6, π/3, π/2}: colour = V, white line V = 0, dashed = failure set."""
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.2), constrained_layout=True)
    vmax = float(np.max(np.abs(np.asarray(gt.values))))
    for ax, th, lab in zip(axes, THETAS, THETA_LABELS):
        xs, ys, S, V = _slice(gt, th)
        im = ax.imshow(V, origin="lower", extent=(xs[0], xs[-1], ys[0], ys[-1]), cmap="RdBu",
                       vmin=-vmax, vmax=vmax)
        ax.contour(xs, ys, V, levels=[0.0], colors="w", linewidths=2)
        _outline(ax, gt, S, xs, ys)
        ax.arrow(0.85, -0.95, 0.15 * math.cos(th), 0.15 * math.sin(th), head_width=0.05, color="k")
        ax.set_title(f"θ = {lab}")
        ax.set_aspect("equal")
    fig.colorbar(im, ax=axes, shrink=0.8, label="V (≥ 0 safe)")
    fig.suptitle(title or f"ground truth '{gt.failure}' (white: V = 0, dashed: failure set)")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_observation_strip(traj, path: Path, num_traj: int = 4, num_frames: int = 8) -> Path:
    """Rows = trajectories, columns = evenly spaced frames; title = step and label."""
    n = min(num_traj, traj.num)
    fig, axes = plt.subplots(n, num_frames, figsize=(1.6 * num_frames, 1.75 * n), squeeze=False)
    img = traj.obs["image"]
    for r in range(n):
        L = int(traj.length[r])
        ts = np.unique(np.linspace(0, L - 1, num_frames).round().astype(int))
        for c in range(num_frames):
            ax = axes[r, c]
            ax.axis("off")
            if c < len(ts):
                t = ts[c]
                ax.imshow(np.asarray(img[r, t]))
                ax.set_title(f"t={t} l={int(traj.label[r, t]):+d}", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_visitation(traj, gt, path: Path, theta: float = 0.0, theta_width: float = math.pi / 8) -> Path:
    """Left: (x, y) visitation heatmap of all valid states; right: states with θ near ``theta``
    over the GT unsafe set at that θ (paper appendix figure)."""
    m = traj.valid_mask()
    s = np.asarray(traj.state)[m]
    v = gt.config.view
    bins = np.linspace(-v, v, 45)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), constrained_layout=True)
    H, _, _ = np.histogram2d(s[:, 0], s[:, 1], bins=[bins, bins])
    im = axes[0].imshow(np.log1p(H.T), origin="lower", extent=(-v, v, -v, v), cmap="viridis")
    fig.colorbar(im, ax=axes[0], label="log(1 + count)")
    axes[0].set_title(f"state visitation ({len(s)} states)")
    dth = np.abs((s[:, 2] - theta + math.pi) % (2 * math.pi) - math.pi)
    sel = s[dth < theta_width]
    xs, ys, S, V = _slice(gt, theta)
    axes[1].contourf(xs, ys, V < 0, levels=[0.5, 1.5], colors=["#f4b6b6"])
    axes[1].contour(xs, ys, V, levels=[0.0], colors="r", linewidths=1)
    H2, _, _ = np.histogram2d(sel[:, 0], sel[:, 1], bins=[bins, bins]) if len(sel) else (np.zeros((44, 44)), 0, 0)
    axes[1].imshow(np.ma.masked_equal(H2.T, 0), origin="lower", extent=(-v, v, -v, v), cmap="Blues", alpha=0.9)
    for ax in axes:
        _outline(ax, gt, S, xs, ys)
        ax.set_aspect("equal")
    axes[1].set_title(f"|θ - {theta:.2f}| < {theta_width:.2f}: {len(sel)} states (red: GT unsafe)")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_ablation(summary: dict, counts, paper: dict, path: Path) -> Path:
    """The dataset-size ablation: B.Acc of LatentSafe and UNISafe (solid, mean ± std over seeds) against the
    number of random trajectories, beside the paper's (dashed) aligned by position -- ``counts`` (ours) and
    ``paper``'s sorted keys label the x axis. ``summary[n][key] = {"mean", "std", "n"}`` as written by
    :func:`unisafe_jax.metrics.mean_std`."""
    fig, ax = plt.subplots(figsize=(6.4, 3.8), constrained_layout=True)
    x = np.arange(len(counts))
    paper_counts = sorted(paper)
    aligned = len(paper_counts) == len(counts)
    for key, label, colour in (("latentsafe_bacc", "LatentSafe", "tab:blue"), ("unisafe_bacc", "UNISafe", "tab:red")):
        m = np.array([summary[n][key]["mean"] for n in counts])
        sd = np.array([summary[n][key]["std"] for n in counts])
        ax.errorbar(x, m, yerr=sd, color=colour, marker="o", capsize=3, label=f"{label} (ours)")
        if aligned:
            ax.plot(x, [paper[n][key] for n in paper_counts], color=colour, ls="--", marker="s", alpha=0.6,
                    label=f"{label} (paper)")
    if aligned:
        ax.set_xticks(x, [f"{n}\n({p})" for n, p in zip(counts, paper_counts)])
        ax.set_xlabel("random trajectories (paper's count in brackets)")
    else:
        ax.set_xticks(x, [str(n) for n in counts])
        ax.set_xlabel("random trajectories")
    ax.set_ylabel("B.Acc of sign(max_a Q)")
    ax.set_ylim(0.45, 1.0)
    ax.axhline(0.5, color="0.6", lw=0.8)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("Dubins dataset-size ablation")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
