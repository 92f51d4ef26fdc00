"""World-model presets against the paper's tables."""

import pytest

from unisafe_jax.world_model import feat_dim, stoch_dim, train_preset, world_model_preset
from unisafe_jax.world_model.config import BLOCKS_OBS_KEYS, task_preset

BLOCKS_SPEC = (("front", (128, 128, 3), "uint8"), ("wrist", (128, 128, 3), "uint8"), ("ee_pose", (7,), "float32"))


def test_blocks_preset_is_the_manipulation_table():
    """Paper, block plucking: 32 x 32 categorical latents, GRU 512, batch 16 x 64, 200k steps, two
    128² cameras + 7-D proprioception (end-effector position + quaternion)."""
    cfg = world_model_preset("blocks", BLOCKS_SPEC, 7)
    assert (cfg.stoch, cfg.discrete, cfg.deter, cfg.cnn_depth) == (32, 32, 512, 32)
    assert stoch_dim(cfg) == 1024 and feat_dim(cfg) == 1536
    assert cfg.image_keys == ("front", "wrist") and cfg.shape_of("ee_pose") == (7,)
    t = train_preset("blocks")
    assert (t.batch_size, t.seq_len, t.steps, t.lr) == (16, 64, 200_000, 1e-4)
    assert BLOCKS_OBS_KEYS == ("front", "wrist", "ee_pose")


def test_paper_preset_per_task():
    assert task_preset("paper", "blocks") == "blocks" and task_preset("paper", "dubins") == "paper"
    assert task_preset("quick", "blocks") == "quick"
    d = world_model_preset("paper", (("image", (128, 128, 3), "uint8"),), 3)
    assert (d.stoch, d.discrete) == (32, 0)                     # Dubins: Gaussian 32
    assert (train_preset("paper").seq_len, train_preset("paper").steps) == (32, 100_000)
    with pytest.raises(ValueError, match="task"):
        task_preset("paper", "jenga")


def test_paper_presets_train_in_bf16_on_gpu_only(monkeypatch):
    """paper / blocks: bfloat16 mixed precision when JAX's backend is a GPU, float32 on CPU; other
    presets float32 everywhere; an explicit compute_dtype wins."""
    import jax

    import unisafe_jax.world_model as wm
    from unisafe_jax.world_model.config import default_compute_dtype

    spec = (("image", (128, 128, 3), "uint8"),)
    assert wm.world_model_preset("paper", spec, 3).compute_dtype == "float32"       # this CPU
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert wm.world_model_preset("paper", spec, 3).compute_dtype == "bfloat16"
    assert wm.world_model_preset("blocks", spec, 7).compute_dtype == "bfloat16"
    assert wm.world_model_preset("quick", (("image", (32, 32, 3), "uint8"),), 3).compute_dtype == "float32"
    assert wm.world_model_preset("paper", spec, 3, compute_dtype="float32").compute_dtype == "float32"
    assert default_compute_dtype("paper", "tpu") == "float32" and default_compute_dtype("smoke", "gpu") == "float32"


def test_parse_overrides_converts_to_the_field_types_and_names_bad_items():
    import dataclasses

    from unisafe_jax.world_model.config import WorldModelConfig, parse_overrides

    got = parse_overrides(["deter=64", "kl_free=0.5", "failure_grad_to_model=False", "failure_weighting=none"], "--x")
    assert got == {"deter": 64, "kl_free": 0.5, "failure_grad_to_model": False, "failure_weighting": "none"}
    assert [type(v) for v in got.values()] == [int, float, bool, str]
    assert parse_overrides([]) == {}
    for bad, word in (("deter=6.5", "not a int"), ("obs_spec=1", "FIELD=VALUE"), ("action_dim=3", "FIELD=VALUE"),
                      ("nope=1", "FIELD=VALUE"), ("deter", "FIELD=VALUE"), ("failure_grad_to_model=yes", "not a bool")):
        with pytest.raises(ValueError, match="--x") as e:
            parse_overrides([bad], "--x")
        assert word in str(e.value), (bad, str(e.value))
    # the values are checked where the config is built
    base = WorldModelConfig(obs_spec=(("image", (8, 8, 3), "uint8"),), action_dim=3)
    with pytest.raises(ValueError, match="failure_weighting"):
        dataclasses.replace(base, **parse_overrides(["failure_weighting=sometimes"]))
