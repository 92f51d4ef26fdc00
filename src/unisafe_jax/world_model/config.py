"""World-model configuration (frozen dataclasses) and presets.

``obs_spec`` lists every observation key the model reads, as ``(key, shape, dtype)`` tuples:
``uint8`` entries of shape ``(H, W, 3)`` are images (all images must share ``H, W``; several
cameras are stacked along channels, as in DreamerV3), ``float32`` entries of shape ``(D,)`` are
vectors (symlog-encoded by an MLP).

The stochastic state is Gaussian with ``stoch`` dimensions when ``discrete == 0`` and
categorical with ``stoch`` groups of ``discrete`` classes (straight-through one-hot samples,
``unimix`` uniform mixing) otherwise. Flattened stochastic size: ``stoch_dim(config)``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from unisafe_jax.cli import select_preset

ObsSpec = tuple[tuple[str, tuple[int, ...], str], ...]
CONV_IMPLS = ("auto", "xla", "patches")


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """Architecture and loss of the Dreamer RSSM world model with a failure-margin head."""

    obs_spec: ObsSpec
    action_dim: int
    deter: int = 512                  # GRU state size
    stoch: int = 32                   # Gaussian dims, or number of categorical groups
    discrete: int = 0                 # 0: Gaussian; > 0: classes per categorical group
    hidden: int = 512                 # RSSM hidden units
    unimix: float = 0.01              # categorical: mix 1% uniform into the probabilities
    min_std: float = 0.1              # Gaussian: std = 2 sigmoid(x / 2) + min_std
    cnn_depth: int = 32               # channels of the first conv; doubles each stride-2 layer
    cnn_kernel: int = 4
    cnn_min_res: int = 4              # stop downsampling at this resolution
    mlp_layers: int = 5               # vector encoder / decoder layers
    mlp_units: int = 512
    failure_layers: int = 2
    failure_units: int = 512
    # loss (DreamerV3): dyn = KL(sg(post) || prior), rep = KL(post || sg(prior)), free bits each
    kl_free: float = 1.0
    kl_dyn_scale: float = 0.5
    kl_rep_scale: float = 0.1
    image_scale: float = 1.0          # image loss = scale * sum over pixels of squared error
    vector_scale: float = 1.0         # vector loss = scale * sum over dims of symlog squared error
    failure_scale: float = 1.0
    failure_weighting: str = "balanced"   # "balanced": each class weighs half; "none"
    failure_max_weight: float = 50.0  # cap on the class weight of the rare class
    failure_lead: int = 0             # train the head to call a step failure when a failure label lies within
                                      # the next failure_lead steps of its trajectory (the authors: 3); 0: the
                                      # labels as recorded. Held-out figures score the recorded labels
    failure_grad_to_model: bool = True    # failure loss shapes the representation (Dreamer heads)
    # Latent overshooting (PlaNet, Hafner et al. 2019): K > 1 adds, for every window step t and every
    # distance j = 2..K, the dynamics KL between the posterior at t + j and the prior imagined j steps
    # open loop from the posterior at t with the true actions, mean over j, weighted
    # kl_dyn_scale * overshoot_scale. 0 / 1: off (DreamerV3's one-step KL only).
    overshoot: int = 0
    overshoot_scale: float = 1.0
    # Open-loop image term: c > 0 imagines from the posterior at window step c to the window's end
    # with the true actions (prior samples) and adds the image (and vector) reconstruction loss of
    # the decoded imagined frames against the true ones, weighted open_loop_scale. Unlike the KL
    # terms it scores the imagined car in pixels, so an ignored action costs the car's displacement.
    # 0: off (the paper's loss).
    open_loop: int = 0
    open_loop_scale: float = 1.0
    # Moving-foreground weighting of the image loss: each pixel's squared error is weighted
    # 1 + image_foreground_weight * |x - median over the window's frames of x| (max over channels),
    # so what moves (the car, a gripper) outweighs the static scene it is a few pixels of. 0: off.
    image_foreground_weight: float = 0.0
    ensemble_heads: int = 0           # EnsembleRSSM baseline: K prior heads sharing the GRU
    compute_dtype: str = "float32"    # "bfloat16": mixed precision -- convs, dense layers and the GRU in bf16;
                                      # parameters, optimiser state, LayerNorms, statistics, KL, losses float32
    scan_unroll: int = 1              # time steps per iteration of the observe scan (lax.scan unroll):
                                      # fewer, larger GPU kernels per sequence; same results
    conv_impl: str = "auto"           # 4x4 convs: "xla" (lax conv; cuDNN) | "patches" (im2col + one matmul per
                                      # layer; networks.conv_patches) | "auto": patches where the training step
                                      # is vmapped over seeds (XLA lowers per-seed convs to grouped convs,
                                      # slow on cuDNN), xla elsewhere. Same parameters and numbers

    def __post_init__(self):
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {self.action_dim}")
        if not self.obs_spec:
            raise ValueError("obs_spec is empty: the model needs at least one observation key")
        if self.failure_weighting not in ("balanced", "none"):
            raise ValueError(f"failure_weighting must be 'balanced' or 'none', got {self.failure_weighting!r}")
        if self.failure_lead < 0:
            raise ValueError(f"failure_lead must be >= 0 steps, got {self.failure_lead}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.overshoot < 0 or not self.overshoot_scale >= 0:
            raise ValueError(f"overshoot must be >= 0 and overshoot_scale >= 0, got {self.overshoot}, "
                             f"{self.overshoot_scale}")
        if not self.image_foreground_weight >= 0:
            raise ValueError(f"image_foreground_weight must be >= 0, got {self.image_foreground_weight}")
        if self.open_loop < 0 or not self.open_loop_scale >= 0:
            raise ValueError(f"open_loop must be >= 0 and open_loop_scale >= 0, got {self.open_loop}, "
                             f"{self.open_loop_scale}")
        if self.conv_impl not in CONV_IMPLS:
            raise ValueError(f"conv_impl must be one of {CONV_IMPLS}, got {self.conv_impl!r}")
        if self.scan_unroll < 1:
            raise ValueError(f"scan_unroll must be >= 1, got {self.scan_unroll}")
        if self.discrete < 0 or self.stoch < 1 or self.deter < 1 or self.ensemble_heads < 0:
            raise ValueError("stoch, deter must be >= 1 and discrete, ensemble_heads >= 0")
        sizes = set()
        for key, shape, dtype in self.obs_spec:
            if dtype == "uint8":
                if len(shape) != 3 or shape[-1] != 3:
                    raise ValueError(f"image obs {key!r} must have shape (H, W, 3), got {shape}")
                h, w, _ = shape
                res = h
                while res > self.cnn_min_res:
                    res //= 2
                if h != w or res != self.cnn_min_res:
                    raise ValueError(f"image obs {key!r}: {h}x{w} must be square, cnn_min_res * 2^k")
                sizes.add((h, w))
            elif dtype == "float32":
                if len(shape) != 1:
                    raise ValueError(f"vector obs {key!r} must have shape (D,), got {shape}")
            else:
                raise ValueError(f"obs {key!r}: dtype must be 'uint8' (image) or 'float32', got {dtype!r}")
        if len(sizes) > 1:
            raise ValueError(f"all images must share one size, got {sorted(sizes)}")

    @property
    def image_keys(self) -> tuple[str, ...]:
        return tuple(k for k, _, d in self.obs_spec if d == "uint8")

    @property
    def vector_keys(self) -> tuple[str, ...]:
        return tuple(k for k, _, d in self.obs_spec if d == "float32")

    @property
    def image_size(self) -> int:
        for _, shape, d in self.obs_spec:
            if d == "uint8":
                return int(shape[0])
        return 0

    def shape_of(self, key: str) -> tuple[int, ...]:
        for k, shape, _ in self.obs_spec:
            if k == key:
                return tuple(shape)
        raise KeyError(f"observation {key!r} is not in obs_spec {[k for k, _, _ in self.obs_spec]}")


def conv_impl(config: WorldModelConfig, vmapped_seeds: bool = False) -> str:
    """The convolution path ``config.conv_impl`` resolves to: ``"auto"`` is ``"patches"`` when the
    computation is vmapped over seeds (``vmapped_seeds``) and ``"xla"`` otherwise."""
    if config.conv_impl != "auto":
        return config.conv_impl
    return "patches" if vmapped_seeds else "xla"


def stoch_dim(config: WorldModelConfig) -> int:
    """Flattened size S of the stochastic state."""
    return config.stoch * config.discrete if config.discrete else config.stoch


def feat_dim(config: WorldModelConfig) -> int:
    """Size S + D of ``get_feat``."""
    return stoch_dim(config) + config.deter


def obs_spec_from_trajectories(traj, keys=None) -> ObsSpec:
    """``obs_spec`` of a :class:`~unisafe_jax.data.trajectories.Trajectories` (all keys by default)."""
    keys = sorted(traj.obs) if keys is None else list(keys)
    spec = []
    for k in keys:
        if k not in traj.obs:
            raise KeyError(f"observation {k!r} not in dataset keys {sorted(traj.obs)}")
        v = traj.obs[k]
        spec.append((k, tuple(int(s) for s in v.shape[2:]), np.dtype(v.dtype).name))
    return tuple(spec)


def parse_overrides(items, flag: str = "--set") -> dict[str, Any]:
    """``FIELD=VALUE`` strings (a CLI's repeatable ``flag``) -> {field: value} of
    :class:`WorldModelConfig` fields, each value converted to the field's type (int, float, bool or
    str); ``obs_spec`` and ``action_dim`` come from the data and cannot be set. Raises ``ValueError``
    naming the flag, the item and the settable fields. The values are checked when the config is
    built (``dataclasses.replace(config, **overrides)`` runs its checks)."""
    fields = {f.name: f for f in dataclasses.fields(WorldModelConfig) if f.name not in ("obs_spec", "action_dim")}
    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = str(item).partition("=")
        if not sep or name not in fields:
            raise ValueError(f"{flag} {item!r}: expected FIELD=VALUE with FIELD a world-model config field "
                             f"({', '.join(fields)})")
        kind = type(fields[name].default)
        try:
            out[name] = ({"true": True, "false": False}[text.lower()] if kind is bool else kind(text))
        except (KeyError, ValueError):
            raise ValueError(f"{flag} {item!r}: {text!r} is not a {kind.__name__}") from None
    return out


def config_to_dict(config: WorldModelConfig) -> dict[str, Any]:
    """A world-model config as JSON types (``obs_spec`` as nested lists; :mod:`unisafe_jax.config_io`)."""
    from unisafe_jax.config_io import config_to_dict as to_dict

    return to_dict(config)


def config_from_dict(d: Mapping[str, Any], source=None) -> WorldModelConfig:
    """:func:`config_to_dict`'s output (e.g. a ``config.json``) -> WorldModelConfig; unknown keys
    are refused (:func:`unisafe_jax.config_io.config_from_dict`)."""
    from unisafe_jax.config_io import config_from_dict as from_dict

    return from_dict(WorldModelConfig, d, source=source)


# Architecture presets: ``paper`` = the authors' Dubins table (Gaussian 32-D stochastic state),
# ``blocks`` = their manipulation table (32 x 32 categorical stochastic state, same widths).
_ARCH = {
    "smoke": dict(deter=32, stoch=8, hidden=32, cnn_depth=4, mlp_layers=2, mlp_units=32,
                  failure_units=32),
    # quick: a CPU-sized model; kernel-2 (non-overlapping, matmul) convolutions run ~1.7x faster than
    # Dreamer's 4x4 ones on XLA:CPU at 32x32 and learn the car as fast (a departure for CPU speed)
    "quick": dict(deter=128, stoch=16, hidden=128, cnn_depth=8, cnn_kernel=2, mlp_layers=2, mlp_units=128,
                  failure_units=128),
    "paper": dict(deter=512, stoch=32, hidden=512, cnn_depth=32, mlp_layers=5, mlp_units=512,
                  failure_units=512),
    "blocks": dict(deter=512, stoch=32, discrete=32, hidden=512, cnn_depth=32, mlp_layers=5, mlp_units=512,
                   failure_units=512),
}
# Observation keys the ``blocks`` preset reads: both 128² cameras + the paper's 7-D proprioception
# (end-effector position 3 + quaternion 4; the env's 8-D ``proprio`` adds the finger opening for the
# scripted / BC controllers, which the paper's world model does not see).
BLOCKS_OBS_KEYS = ("front", "wrist", "ee_pose")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation and bookkeeping of :func:`train_world_model`."""

    steps: int = 100_000
    batch_size: int = 16
    seq_len: int = 32
    lr: float = 1e-4
    adam_eps: float = 1e-8
    grad_clip: float = 1000.0         # global-norm clipping (DreamerV3 model_grad_clip)
    chunk: int = 100                  # train steps per host iteration (one jitted lax.scan)
    scan_chunk: str = "auto"          # "auto": lax.scan on GPU / TPU, a host loop of jitted steps
                                      # on CPU (XLA:CPU runs 4x4 convs ~8x slower inside while loops);
                                      # "scan" | "loop" force one (quick: "scan", its convs are matmuls)
    checkpoint_every: int = 5000      # steps (rounded up to whole chunks)
    keep_checkpoints: int = 2


    def __post_init__(self):
        if self.scan_chunk not in ("auto", "scan", "loop"):
            raise ValueError(f"scan_chunk must be 'auto', 'scan' or 'loop', got {self.scan_chunk!r}")
        if min(self.steps, self.batch_size, self.seq_len, self.chunk) < 1 and self.steps != 0:
            raise ValueError("steps, batch_size, seq_len and chunk must be >= 1")


_TRAIN = {
    "smoke": TrainConfig(steps=20, batch_size=4, seq_len=8, lr=1e-3, chunk=10, checkpoint_every=10),
    # quick: lax.scan chunks on the CPU too -- its kernel-2 convolutions are matmuls (PatchConv), which
    # XLA:CPU runs as fast inside a while loop; 1.4x the host loop's steps/s (25.8 vs 18.4, 2-core CPU)
    "quick": TrainConfig(steps=2000, batch_size=16, seq_len=16, lr=1e-3, chunk=100,
                         checkpoint_every=500, scan_chunk="scan"),
    "paper": TrainConfig(),
    "blocks": TrainConfig(steps=200_000, batch_size=16, seq_len=64),
}

PRESET_NAMES = tuple(_ARCH)


def task_preset(name: str, task: str) -> str:
    """The world-model preset for a run preset and task: ``paper`` on the block task is ``blocks``
    (the paper's manipulation table); everything else keeps its name."""
    if task not in ("dubins", "blocks"):
        raise ValueError(f"unknown task {task!r}; choose 'dubins' or 'blocks'")
    return "blocks" if (task == "blocks" and name == "paper") else name


# Presets whose compute dtype follows the backend (unless overridden): bfloat16 mixed precision on a GPU
# (tensor cores; parameters, optimiser state, LayerNorms, statistics and losses stay float32 -- see
# WorldModelConfig.compute_dtype), float32 on CPU / TPU. The config then records the concrete dtype, so a
# GPU-trained stage and a CPU-trained one never share a cache key.
BACKEND_DTYPE_PRESETS = ("paper", "blocks")


def default_compute_dtype(name: str, backend: str | None = None) -> str:
    """The compute dtype preset ``name`` gets on ``backend`` (default: JAX's default backend):
    ``bfloat16`` for :data:`BACKEND_DTYPE_PRESETS` on a GPU, ``float32`` otherwise."""
    if name not in BACKEND_DTYPE_PRESETS:
        return "float32"
    if backend is None:
        import jax

        backend = jax.default_backend()
    return "bfloat16" if backend == "gpu" else "float32"


def world_model_preset(name: str, obs_spec: ObsSpec, action_dim: int, **overrides) -> WorldModelConfig:
    """Architecture preset ``smoke`` | ``quick`` | ``paper`` (Dubins table) | ``blocks`` (manipulation
    table: 32 x 32 categorical latents) for the given observations/actions. ``paper`` and ``blocks``
    train in bfloat16 mixed precision on a GPU and in float32 elsewhere (:func:`default_compute_dtype`;
    ``compute_dtype=`` overrides)."""
    arch = dict(select_preset(_ARCH, name, "world-model preset"))
    arch["compute_dtype"] = default_compute_dtype(name)
    arch.update(overrides)
    return WorldModelConfig(obs_spec=tuple(obs_spec), action_dim=int(action_dim), **arch)


def train_preset(name: str, **overrides) -> TrainConfig:
    """Training preset; ``paper`` = batch 16 x 32, 100k steps, Adam 1e-4 (Dubins table);
    ``blocks`` = batch 16 x 64, 200k steps, Adam 1e-4 (manipulation table)."""
    cfg = select_preset(_TRAIN, name, "training preset")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg
