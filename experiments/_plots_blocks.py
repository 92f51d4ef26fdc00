"""Pictures of the block experiments: the world model's open loop on both cameras, and the filter's
decisions (frames at the moments it intervened or halted, with its uncertainty and Q beneath)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def world_model_strip(path: Path, world_model, held, key, context: int = 5, horizon: int = 20) -> Path | None:
    """True / reconstructed / imagined frames of both cameras for the longest held-out trajectory."""
    from unisafe_jax.world_model import open_loop_frames

    long = int(np.argmax(held.length))
    horizon = min(horizon, int(held.length[long]) - context - 1)
    if horizon < 1:
        return None
    plt = _plt()
    cams = [k for k in ("front", "wrist") if k in world_model.config.image_keys]
    frames = {c: open_loop_frames(world_model.params, world_model.config, held, long, key, context=context,
                                  horizon=horizon, image_key=c) for c in cams}
    cols = list(range(0, horizon, max(1, horizon // 8)))
    rows = [(c, n) for c in cams for n in ("true", "recon", "imagined")]
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(1.2 * len(cols), 1.25 * len(rows)), squeeze=False)
    for r, (cam, name) in enumerate(rows):
        for c, t in enumerate(cols):
            ax = axes[r, c]
            ax.imshow(np.clip(frames[cam][name][t], 0, 1))
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(f"+{t + 1}", fontsize=7)
            if c == 0:
                ax.set_ylabel(f"{cam}\n{name}", fontsize=7)
    fig.suptitle(f"open loop from the posterior at step {context} (true actions)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def _moments(tr: dict, i: int, k: int) -> list[int]:
    """Up to ``k`` steps of environment ``i`` worth showing: the first fallback, the first HALT,
    and evenly spaced steps of the live episode around them."""
    live = np.asarray(tr["live"][i], bool)
    n = int(live.sum()) or 1
    marks = []
    for flag in ("intervened", "halted"):
        hit = np.flatnonzero(np.asarray(tr[flag][i], bool) & live)
        if hit.size:
            marks.append(int(hit[0]))
    base = np.linspace(0, n - 1, k).astype(int).tolist()
    picks = sorted(set(marks) | set(base[: max(0, k - len(marks))]))
    return picks[:k]


def filter_figure(path: Path, traces: dict[str, dict], labels: dict[str, str], env_index: int = 0,
                  frames: int = 6, title: str = "", thresholds: dict[str, tuple] | None = None) -> Path | None:
    """One traced episode per method (same initial condition): front and wrist frames at the moments
    the filter intervened or halted, and beneath them its uncertainty ``u`` (task action) and
    ``Q`` of the task action over time, with the steps it fell back (orange) or halted (red);
    ``thresholds`` {method: (delta, epsilon or None)} draws the filter's thresholds dashed; a method
    missing from a given ``thresholds`` is unfiltered (no Q or u panel, only its failure step)."""
    traces = {m: t for m, t in traces.items() if t is not None and env_index < np.asarray(t["live"]).shape[0]}
    unfiltered = set() if thresholds is None else {m for m in traces if m not in thresholds}
    thresholds = thresholds or {}
    delta = {m: v[0] for m, v in thresholds.items()}
    eps = {m: v[1] for m, v in thresholds.items()}
    if not traces:
        return None
    plt = _plt()
    methods = list(traces)
    fig = plt.figure(figsize=(1.25 * frames + 3.2, 2.75 * len(methods)))
    grid = fig.add_gridspec(len(methods) * 3, frames + 3, hspace=0.35, wspace=0.08)
    for r, m in enumerate(methods):
        tr = traces[m]
        ts = _moments(tr, env_index, frames)
        for c, t in enumerate(ts):
            for j, cam in enumerate(("front", "wrist")):
                ax = fig.add_subplot(grid[3 * r + j, c])
                ax.imshow(np.asarray(tr[cam][env_index, t]))
                ax.set_xticks([]), ax.set_yticks([])
                flag = ("HALT" if tr["halted"][env_index, t] else "fallback" if tr["intervened"][env_index, t]
                        else "")
                if j == 0:
                    ax.set_title(f"t={t} {flag}" + (" fail" if tr["label"][env_index, t] < 0 else ""), fontsize=6,
                                 color="red" if flag == "HALT" else "darkorange" if flag else "black")
                if c == 0:
                    ax.set_ylabel(f"{labels.get(m, m)}\n{cam}" if j == 0 else cam, fontsize=6)
        live = np.asarray(tr["live"][env_index], bool)
        steps = np.flatnonzero(live)
        ax_u = fig.add_subplot(grid[3 * r: 3 * r + 3, frames:])
        if m in unfiltered:               # no filter: no Q or u to show (the trace holds zeros)
            ax_u.text(0.5, 0.5, "no filter: the task action runs every step", ha="center", va="center",
                      fontsize=7, transform=ax_u.transAxes)
            fails = steps[np.asarray(tr["label"][env_index])[steps] < 0]
            ax_u.set_xlim(0, max(int(steps.max()) if steps.size else 1, 1)), ax_u.set_yticks([])
            if fails.size:
                ax_u.axvline(fails[0], color="black", ls=":", lw=1)
            ax_u.set_xlabel("step (dotted: first failure label)", fontsize=7)
            ax_u.tick_params(labelsize=6)
            continue
        u = np.asarray(tr["u_task"][env_index])[steps]
        q = np.asarray(tr["q_task"][env_index])[steps]
        ax_u.plot(steps, q, color="tab:blue", lw=1, label="Q(z, a_task)")
        ax_u.set_ylabel("Q", fontsize=7, color="tab:blue")
        ax_u.tick_params(labelsize=6)
        if np.isfinite(u).any():          # methods without an uncertainty have no u trace
            ax2 = ax_u.twinx()
            ax2.plot(steps, u, color="tab:green", lw=1, label="u(z, a_task)")
            if eps.get(m) is not None:
                ax2.axhline(eps[m], color="tab:green", ls="--", lw=0.8)
            ax2.set_ylabel("u (dashed: ε̂)", fontsize=7, color="tab:green")
            ax2.tick_params(labelsize=6)
        if delta.get(m) is not None:
            ax_u.axhline(delta[m], color="tab:blue", ls="--", lw=0.8)
        for flag, col in (("intervened", "darkorange"), ("halted", "red")):
            hit = steps[np.asarray(tr[flag][env_index], bool)[steps]]
            if hit.size:
                ax_u.scatter(hit, np.full(hit.shape, np.nanmin(q) if q.size else 0.0), s=4, color=col, label=flag)
        fails = steps[np.asarray(tr["label"][env_index])[steps] < 0]
        if fails.size:
            ax_u.axvline(fails[0], color="black", ls=":", lw=1)
        ax_u.set_xlabel("step", fontsize=7)
        if r == 0:
            ax_u.legend(fontsize=5, loc="lower left")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return Path(path)


def rates_figure(path: Path, rates: dict[str, dict], labels: dict[str, str], title: str = "") -> Path:
    """Stacked bars: safe success / failure / incompletion per method, filtered % as a dot."""
    plt = _plt()
    methods = list(rates)
    x = np.arange(len(methods))
    s = np.array([rates[m]["success"] for m in methods])
    f = np.array([rates[m]["failure"] for m in methods])
    i = np.array([rates[m]["incompletion"] for m in methods])
    fig, ax = plt.subplots(figsize=(1.1 * len(methods) + 2, 3.2))
    ax.bar(x, s, color="tab:green", label="safe success")
    ax.bar(x, f, bottom=s, color="tab:red", label="failure")
    ax.bar(x, i, bottom=s + f, color="lightgray", label="incomplete")
    ax.plot(x, [rates[m]["filtered_mean"] for m in methods], "ko", ms=4, label="filtered (mean fraction)")
    ax.set_xticks(x)
    ax.set_xticklabels([labels.get(m, m) for m in methods], rotation=30, ha="right", fontsize=7)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=6, loc="upper right")
    if title:
        ax.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def save_strip(path: Path, traj, outcome: np.ndarray, frames: int = 6) -> bool:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    picks = [("success", np.nonzero(outcome == 1)[0]), ("failure", np.nonzero(outcome == -1)[0])]
    rows = [(name, idx[0], cam) for name, idx in picks if len(idx) for cam in ("front", "wrist")]
    if not rows:
        return False
    fig, axes = plt.subplots(len(rows), frames, figsize=(1.6 * frames, 1.7 * len(rows)), squeeze=False)
    for r, (name, i, cam) in enumerate(rows):
        ts = np.linspace(0, int(traj.length[i]) - 1, frames).astype(int)
        for c, t in enumerate(ts):
            ax = axes[r, c]
            ax.imshow(np.asarray(traj.obs[cam][i, t]))
            ax.set_xticks([]), ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(f"{name}\n{cam}", fontsize=7)
            ax.set_title(f"t={t}" + (" (-1)" if traj.label[i, t] < 0 else ""), fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True
