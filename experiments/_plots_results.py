"""Plots of the Dubins experiment results: learned vs ground-truth value slices, uncertainty
heatmaps and the conformal calibration histogram."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _grid(eval_npz, key):
    s = eval_npz["states"]
    xs = np.unique(s[:, 0])
    ths = np.unique(s[:, 2])
    return xs, ths, eval_npz[key].reshape(len(ths), len(xs), len(xs))


def value_slices(path: Path, evals: dict[str, dict], num_slices: int = 4, title: str = "") -> Path:
    """Rows: methods; columns: theta slices. Colour = learned V (red < 0 < blue); black contour =
    learned zero level; dashed = ground-truth zero level."""
    names = list(evals)
    any_ev = evals[names[0]]
    xs, ths, _ = _grid(any_ev, "value")
    idx = np.linspace(0, len(ths) - 1, min(num_slices, len(ths))).round().astype(int)
    fig, axes = plt.subplots(len(names), len(idx), figsize=(3 * len(idx), 3 * len(names)), squeeze=False)
    for r, name in enumerate(names):
        _, _, v = _grid(evals[name], "value")
        _, _, g = _grid(evals[name], "gt_value")
        for c, i in enumerate(idx):
            ax = axes[r, c]
            lim = max(1e-6, float(np.nanmax(np.abs(v[i]))))
            ax.imshow(v[i].T, origin="lower", extent=(xs[0], xs[-1], xs[0], xs[-1]), cmap="RdBu",
                      vmin=-lim, vmax=lim)
            X, Y = np.meshgrid(xs, xs, indexing="ij")
            if np.nanmin(v[i]) < 0 < np.nanmax(v[i]):
                ax.contour(X, Y, v[i], levels=[0.0], colors="k", linewidths=1.2)
            if np.nanmin(g[i]) < 0 < np.nanmax(g[i]):
                ax.contour(X, Y, g[i], levels=[0.0], colors="k", linestyles="--", linewidths=1.0)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"θ = {math.degrees(ths[i]):.0f}°")
            if c == 0:
                ax.set_ylabel(name)
    fig.suptitle(title or "learned V (colour, solid zero level) vs ground truth (dashed)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def uncertainty_heatmaps(path: Path, eval_npz: dict, epsilon: float | None, num_slices: int = 4,
                         title: str = "") -> Path:
    """u(z, a) for the three actions at several theta slices; white contour = epsilon_hat."""
    u = eval_npz["uncertainty"]
    if u.size == 0:
        return None
    s = eval_npz["states"]
    xs = np.unique(s[:, 0])
    ths = np.unique(s[:, 2])
    u = u.reshape(len(ths), len(xs), len(xs), -1)
    idx = np.linspace(0, len(ths) - 1, min(num_slices, len(ths))).round().astype(int)
    labels = ["u = -1.25", "u = 0", "u = +1.25"]
    fig, axes = plt.subplots(u.shape[-1], len(idx), figsize=(3 * len(idx), 3 * u.shape[-1]), squeeze=False)
    lo, hi = np.nanpercentile(u, 1), np.nanpercentile(u, 99)
    if epsilon is not None and np.isfinite(epsilon):
        lo, hi = min(lo, float(epsilon)), max(hi, float(epsilon))   # eps_hat on the scale even if no state reaches it
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    for a in range(u.shape[-1]):
        for c, i in enumerate(idx):
            ax = axes[a, c]
            im = ax.imshow(u[i, :, :, a].T, origin="lower", extent=(xs[0], xs[-1], xs[0], xs[-1]),
                           cmap="magma", vmin=lo, vmax=hi)
            if epsilon is not None and np.nanmin(u[i, :, :, a]) < epsilon < np.nanmax(u[i, :, :, a]):
                ax.contour(X, Y, u[i, :, :, a], levels=[epsilon], colors="w", linewidths=1.0)
            ax.set_xticks([])
            ax.set_yticks([])
            if a == 0:
                ax.set_title(f"θ = {math.degrees(ths[i]):.0f}°")
            if c == 0:
                ax.set_ylabel(labels[a] if a < 3 else f"a{a}")
    cb = fig.colorbar(im, ax=axes, shrink=0.6, label="uncertainty")
    if epsilon is not None and lo <= epsilon <= hi:
        cb.ax.axhline(epsilon, color="c", linewidth=2.5)
        cb.ax.text(-0.6, epsilon, "ε̂", transform=cb.ax.get_yaxis_transform(), va="center", ha="right", color="c")
    fig.suptitle(title or "epistemic uncertainty of each action (white contour, cyan line on the bar: ε̂)")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def calibration_histogram(path: Path, scores, epsilon: float, title: str = "") -> Path:
    """Histogram of per-trajectory calibration scores with the conformal threshold."""
    scores = np.asarray(scores, np.float64)
    scores = scores[np.isfinite(scores)]
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.hist(scores, bins=min(50, max(5, scores.size // 5)), color="0.6")
    ax.axvline(epsilon, color="r", label=f"ε̂ = {epsilon:.3g}")
    ax.set_xlabel("trajectory score (1 − α_trans quantile of u_t)")
    ax.set_ylabel("calibration trajectories")
    ax.legend()
    ax.set_title(title or "conformal calibration")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)
