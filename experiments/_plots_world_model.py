"""The world model's open-loop strip: true, reconstructed and imagined frames side by side."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def open_loop_strip(path: Path, world_model, held, key, context: int = 5, horizon: int = 20) -> Path | None:
    """Frames of the longest held-out trajectory: ``true`` / ``recon`` (posterior) / ``imagined``
    (open loop from the posterior at ``context`` with the true actions). None if too short."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from unisafe_jax.world_model import open_loop_frames

    long = int(np.argmax(held.length))
    if int(held.length[long]) < context + 2:
        return None
    frames = open_loop_frames(world_model.params, world_model.config, held, long, key, context=context, horizon=horizon)
    h = frames["true"].shape[0]
    cols = list(range(0, h, max(1, h // 10)))
    fig, axes = plt.subplots(3, len(cols), figsize=(1.3 * len(cols), 4.2), squeeze=False)
    for r, name in enumerate(("true", "recon", "imagined")):
        for c, t in enumerate(cols):
            ax = axes[r, c]
            ax.imshow(np.clip(frames[name][t], 0, 1))
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(f"+{t + 1}", fontsize=8)
            if c == 0:
                ax.set_ylabel(name, fontsize=9)
    fig.suptitle(f"open loop from the posterior at step {context} (true actions)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
