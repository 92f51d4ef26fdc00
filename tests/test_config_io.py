"""unisafe_jax.config_io: configuration dataclasses -> JSON -> the same dataclass, and clear errors
on keys the class does not have (issue 33: one helper for every ``load``)."""

from __future__ import annotations

import dataclasses
import functools
import json
import typing

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from unisafe_jax.config_io import config_from_dict, config_to_dict


@dataclasses.dataclass(frozen=True)
class Inner:
    corner: tuple[float, float] = (0.0, 1.0)
    count: int | None = None


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str
    hidden: tuple[int, ...] = (4, 4)
    spec: tuple[tuple[str, tuple[int, ...], str], ...] = (("image", (8, 8, 3), "uint8"),)
    maybe: tuple[int, ...] | None = None
    bare: tuple = ()
    inner: Inner = Inner()
    flag: bool = False


def _json_round_trip(cfg):
    return config_from_dict(type(cfg), json.loads(json.dumps(config_to_dict(cfg))))


def test_known_instance_against_a_hand_written_dict():
    cfg = Outer("a", hidden=(1, 2, 3), spec=(("front", (4, 4, 3), "uint8"), ("pose", (7,), "float32")),
                maybe=(5,), bare=(1, "x"), inner=Inner((0.5, -0.5), 3), flag=True)
    expected = {"name": "a", "hidden": [1, 2, 3], "spec": [["front", [4, 4, 3], "uint8"], ["pose", [7], "float32"]],
                "maybe": [5], "bare": [1, "x"], "inner": {"corner": [0.5, -0.5], "count": 3}, "flag": True}
    assert config_to_dict(cfg) == expected
    back = config_from_dict(Outer, expected)
    assert back == cfg
    # lists are tuples again, at every depth (== alone would not tell: (1,) != [1] but check types too)
    assert type(back.hidden) is tuple and type(back.spec[1][1]) is tuple and type(back.inner.corner) is tuple
    assert type(back.maybe) is tuple and type(back.bare) is tuple and isinstance(back.inner, Inner)


ints = st.integers(-10**6, 10**6)
floats = st.floats(allow_nan=False, allow_infinity=False, width=32)
names = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=8)
inner = st.builds(Inner, corner=st.tuples(floats, floats), count=st.none() | ints)
outer = st.builds(
    Outer, name=names, hidden=st.lists(ints, max_size=5).map(tuple),
    spec=st.lists(st.tuples(names, st.lists(st.integers(1, 256), max_size=3).map(tuple), st.sampled_from(
        ["uint8", "float32"])), max_size=3).map(tuple),
    maybe=st.none() | st.lists(ints, max_size=3).map(tuple), bare=st.lists(ints | names, max_size=3).map(tuple),
    inner=inner, flag=st.booleans())


@settings(max_examples=200, deadline=None)
@given(outer)
def test_round_trip_through_json_text(cfg):
    back = _json_round_trip(cfg)
    assert back == cfg and hash(back) == hash(cfg)          # frozen and hashable: usable as a jit static
    assert json.dumps(config_to_dict(back)) == json.dumps(config_to_dict(cfg))


@functools.lru_cache(maxsize=1)
def _real_configs():
    from unisafe_jax.envs.dubins import DubinsConfig
    from unisafe_jax.offline_rl.reward import RewardConfig
    from unisafe_jax.reachability.ddqn import DDQNConfig
    from unisafe_jax.reachability.sac import SACConfig
    from unisafe_jax.uncertainty.ensemble import EnsembleConfig
    from unisafe_jax.uncertainty.flows import FlowConfig
    from unisafe_jax.world_model import train_preset, world_model_preset

    spec = (("front", (16, 16, 3), "uint8"), ("ee_pose", (7,), "float32"))
    return [SACConfig(), DDQNConfig(), RewardConfig(), EnsembleConfig(num_members=3, d_in=5, d_out=4),
            FlowConfig(dim=3), DubinsConfig(), world_model_preset("smoke", spec, 7), train_preset("smoke")]


@settings(max_examples=50, deadline=None)
@given(hidden=st.lists(st.integers(1, 512), min_size=1, max_size=4).map(tuple), lo=st.floats(0.0, 0.5),
       which=st.integers(0, 7))
def test_the_package_configs_round_trip(hidden, lo, which):
    cfg = _real_configs()[which]
    hints = typing.get_type_hints(type(cfg))
    # every layer-width field (tuple[int, ...]) gets the drawn tuple
    over = {k: hidden for k in ("actor_hidden", "critic_hidden", "hidden", "hidden_mults")
            if k in hints and typing.get_origin(hints[k]) is tuple}
    if hasattr(cfg, "rect_min"):
        over["rect_min"] = (lo, -0.35)
    cfg = dataclasses.replace(cfg, **over)
    assert _json_round_trip(cfg) == cfg


def test_an_unknown_key_is_refused_naming_it_and_the_class():
    from unisafe_jax.reachability.sac import SACConfig

    d = config_to_dict(SACConfig())
    with pytest.raises(ValueError, match=r"run/reachability.json: SACConfig: unknown key\(s\) \['colour'\] for "
                                         r"SACConfig; its fields: \[.*'actor_hidden'"):
        config_from_dict(SACConfig, {**d, "colour": "red"}, source="run/reachability.json")
    with pytest.raises(ValueError, match=r"Outer\.inner: unknown key\(s\) \['depth'\] for Inner"):
        config_from_dict(Outer, {"name": "a", "inner": {"corner": [0, 1], "depth": 2}})


def test_other_bad_input_is_refused():
    with pytest.raises(ValueError, match=r"Outer: missing required key\(s\) \['name'\]"):
        config_from_dict(Outer, {"hidden": [1]})
    with pytest.raises(ValueError, match=r"Outer\.inner\.corner: expected 2 items"):
        config_from_dict(Outer, {"name": "a", "inner": {"corner": [0, 1, 2]}})
    with pytest.raises(ValueError, match=r"Outer\.inner: expected a JSON object for Inner, got list"):
        config_from_dict(Outer, {"name": "a", "inner": [1, 2]})
    with pytest.raises(ValueError, match="expected a JSON object for Outer"):
        config_from_dict(Outer, [["name", "a"]])
    with pytest.raises(TypeError, match="not a dataclass type"):
        config_from_dict(dict, {})
    with pytest.raises(TypeError, match="expected a dataclass instance"):
        config_to_dict(Outer)


def test_missing_fields_with_defaults_take_them():
    # a file written before a field existed still loads
    assert config_from_dict(Outer, {"name": "a"}) == Outer("a")


@pytest.mark.parametrize("load", ["reward", "task_policy", "reachability"])
def test_every_load_refuses_an_unknown_config_key(tmp_path, load):
    # the config is rebuilt before the parameters are read: a config.json alone shows the error
    from unisafe_jax.offline_rl.lompo import TaskPolicy
    from unisafe_jax.offline_rl.reward import RewardConfig, RewardModel
    from unisafe_jax.reachability.api import SafetyValue
    from unisafe_jax.reachability.sac import SACConfig

    if load == "reward":
        info, cls = {"config": {**config_to_dict(RewardConfig()), "hiden": [8]}, "mean": 0.0, "std": 1.0}, RewardModel
    elif load == "task_policy":
        info, cls = {"config": {**config_to_dict(SACConfig()), "hiden": [8]}, "action_dim": 2, "penalty": 1.0}, \
            TaskPolicy
    else:
        info, cls = {"solver": "sac", "config": {**config_to_dict(SACConfig()), "hiden": [8]}}, SafetyValue
    (tmp_path / f"{load}.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=rf"{load}.json: SACConfig|{load}.json: RewardConfig"):
        cls.load(tmp_path)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['hiden'\]"):
        cls.load(tmp_path)


def test_world_model_config_files_round_trip_and_refuse_unknown_keys():
    from unisafe_jax.world_model import world_model_preset
    from unisafe_jax.world_model.config import WorldModelConfig, config_from_dict as wm_from_dict, config_to_dict as wm_to_dict

    cfg = world_model_preset("smoke", (("image", (16, 16, 3), "uint8"),), 3)
    d = json.loads(json.dumps(wm_to_dict(cfg)))
    assert d["obs_spec"] == [["image", [16, 16, 3], "uint8"]]
    assert wm_from_dict(d) == cfg and isinstance(wm_from_dict(d), WorldModelConfig)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['layers'\] for WorldModelConfig"):
        wm_from_dict({**d, "layers": 3})
