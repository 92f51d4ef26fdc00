"""Saved filter v2 (issue 31): parts tied together by hashes, every manifest field typed and
range-checked, a save that fails leaves the old filter, the task recorded and checked, the filter a
pytree, a named HALT action."""

import dataclasses
import json
import shutil
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.filter import SafetyFilter, load_filter, save_filter

from tests.conftest import SIZE

OBSTACLE = {"env": "dubins", "failure": "obstacle"}


def _obs(b=4, seed=0):
    return {"image": jax.random.randint(jax.random.PRNGKey(seed), (b, SIZE, SIZE, 3), 0, 255).astype(jnp.uint8)}


def _q(flt):
    _, _, info = flt(flt.init(4), _obs(), jnp.array([0, 1, 2, 1]))
    return np.asarray(info["q_task"])


@pytest.fixture(scope="module")
def saved(dubins_parts, tmp_path_factory):
    """One filter saved with a task, and a second one whose value differs (another run's)."""
    wm, u, value = dubins_parts
    root = tmp_path_factory.mktemp("filters")
    save_filter(root / "a", wm, u, value, task=OBSTACLE)
    other = dataclasses.replace(value, params=jax.tree_util.tree_map(lambda x: x * 1.5 + 0.01, value.params))
    save_filter(root / "b", wm, u, other, task=OBSTACLE)
    return root


def _copy(saved, tmp_path, name="a"):
    shutil.copytree(saved / name, tmp_path / name)
    return tmp_path / name


def _edit(d, fn):
    path = d / "filter.json"
    man = json.loads(path.read_text())
    fn(man)
    path.write_text(json.dumps(man))


def test_a_part_copied_from_another_filter_is_refused(saved, tmp_path):
    d = _copy(saved, tmp_path)
    assert not np.array_equal(_q(load_filter(d)), _q(load_filter(saved / "b")))   # the two values decide apart
    shutil.rmtree(d / "value")
    shutil.copytree(saved / "b" / "value", d / "value")
    with pytest.raises(ValueError, match="part 'value'.*content hash"):
        load_filter(d)


def test_a_part_with_another_configuration_is_refused(saved, tmp_path):
    """Even with its hash re-stamped, a part whose configuration is not the saved one is refused."""
    from unisafe_jax.saved_filter import directory_sha256

    d = _copy(saved, tmp_path)
    rec = d / "value" / "reachability.json"
    info = json.loads(rec.read_text())
    info["kappa"] = 3.0
    rec.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="part 'value'.*content hash"):
        load_filter(d)
    _edit(d, lambda m: m["parts"]["value"].update(sha256=directory_sha256(d / "value")))
    with pytest.raises(ValueError, match="part 'value' has another configuration"):
        load_filter(d)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["filter_config"].pop("epsilon"), r"filter_config: missing required key\(s\) \['epsilon'\]"),
    (lambda m: m["filter_config"].update(delta=-1000), r"filter_config.delta: must lie in \[0.0, 1.0\], got -1000"),
    (lambda m: m["filter_config"].update(delta="0.05"), r"filter_config.delta: must be a number, got a string '0.05'"),
    (lambda m: m["filter_config"].update(epsilon=None), r"filter_config.epsilon: must be a number, got null"),
    (lambda m: m["filter_config"].update(latch_halt="yes"), r"filter_config.latch_halt: must be true or false"),
    (lambda m: m["filter_config"].update(colour=1), r"filter_config: unknown key\(s\) \['colour'\]"),
    (lambda m: m["filter_config"].update(on_halt="freeze"), r"filter_config.on_halt: must be one of"),
    (lambda m: m["filter_config"].update(fallback="brake"), r"filter_config.fallback: must be one of"),
    (lambda m: m["filter_config"].update(latch_fallback=1), r"filter_config.latch_fallback: must be true or false"),
    (lambda m: m.update(extra=1), r"manifest: unknown key\(s\) \['extra'\]"),
    (lambda m: m.pop("task"), r"manifest: missing required key\(s\) \['task'\]"),
    (lambda m: m["action_space"].update(dim=2.5), r"action_space.dim: must be an integer"),
    (lambda m: m.update(halt_hold_dims=[7]), r"halt_hold_dims\[0\]: must lie in \[0, 2\]"),
    (lambda m: m["parts"]["value"].update(sha256="x"), r"parts.value.sha256: must be a 64-digit hex"),
    (lambda m: m.update(format_version=1), r"format_version: 1 != 2.*re-save"),
])
def test_every_manifest_field_is_typed_and_checked(saved, tmp_path, edit, message):
    d = _copy(saved, tmp_path)
    _edit(d, edit)
    with pytest.raises(ValueError, match=message):
        load_filter(d)


def test_what_a_halt_executes_is_saved_and_an_older_manifest_reads_as_stop(dubins_parts, saved, tmp_path):
    from unisafe_jax.filter import FilterConfig

    wm, u, value = dubins_parts
    save_filter(tmp_path / "f", wm, u, value, FilterConfig(on_halt="fallback", latch_halt=False), task=OBSTACLE)
    flt = load_filter(tmp_path / "f")
    assert flt.config.on_halt == "fallback" and flt.config.latch_halt is False
    d = _copy(saved, tmp_path)
    _edit(d, lambda m: m["filter_config"].pop("on_halt"))      # a filter saved before on_halt existed
    assert load_filter(d).config.on_halt == "stop"
    save_filter(tmp_path / "g", wm, u, value, FilterConfig(latch_fallback=True), task=OBSTACLE)
    assert load_filter(tmp_path / "g").config.latch_fallback is True
    _edit(d, lambda m: [m["filter_config"].pop(k) for k in ("fallback", "latch_fallback")])   # older still
    cfg = load_filter(d).config
    assert cfg.fallback == "policy" and cfg.latch_fallback is False
    with pytest.raises(ValueError, match="continuous"):       # a discrete (DDQN) filter has no hold
        save_filter(tmp_path / "h", wm, u, value, FilterConfig(fallback="hold"), task=OBSTACLE)


def test_a_failed_save_leaves_the_old_filter_loadable(dubins_parts, saved, tmp_path, monkeypatch):
    """A save that fails part-way (a full disk while writing the value) leaves the old filter whole."""
    from unisafe_jax.reachability.api import SafetyValue

    wm, u, value = dubins_parts
    d = _copy(saved, tmp_path)
    before = sorted(p.relative_to(d).as_posix() for p in d.rglob("*"))
    q_before = _q(load_filter(d))

    def full_disk(self, directory):
        (directory).mkdir(parents=True)
        (directory / "params.msgpack").write_bytes(b"half")
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(SafetyValue, "save", full_disk)
    with pytest.raises(OSError, match="No space"):
        save_filter(d, wm, u, value, task=OBSTACLE)
    assert sorted(p.relative_to(d).as_posix() for p in d.rglob("*")) == before
    assert not list(tmp_path.glob(".a.new-*"))                  # the temporary directory is gone
    np.testing.assert_array_equal(_q(load_filter(d)), q_before)
    monkeypatch.undo()
    save_filter(d, wm, u, value, task={"env": "dubins", "failure": "bands"})   # a good save replaces it
    assert load_filter(d).manifest["task"]["failure"] == "bands"


def test_save_refuses_to_replace_a_directory_that_is_not_a_filter(dubins_parts, tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a saved filter"):
        save_filter(tmp_path / "mine", *dubins_parts)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_task_and_data_fingerprint_are_recorded_and_checked(dubins_parts, saved, tmp_path):
    from unisafe_jax.saved_filter import check_task, trajectories_fingerprint

    flt = load_filter(saved / "a")
    assert flt.manifest["task"] == OBSTACLE
    check_task(flt, env="dubins", failure="obstacle")
    with pytest.raises(ValueError, match="trained for failure set 'obstacle'.*'bands'"):
        check_task(flt, env="dubins", failure="bands")
    with pytest.raises(ValueError, match="trained for env 'dubins'"):
        check_task(flt, env="blocks")
    data = types.SimpleNamespace(length=np.array([3, 2]), action=np.zeros((2, 3, 3), np.float32),
                                 label=np.ones((2, 3), np.int8), obs={"image": np.zeros((2, 3, 4, 4, 3), np.uint8)})
    fp = trajectories_fingerprint(data)
    data.action[1, 0, 2] = 1.0
    assert trajectories_fingerprint(data) != fp                  # one action changed: another fingerprint
    save_filter(tmp_path / "f", *dubins_parts, task=OBSTACLE, data=data)
    assert load_filter(tmp_path / "f").manifest["data_fingerprint"] == trajectories_fingerprint(data)
    with pytest.raises(ValueError, match="task must be"):
        save_filter(tmp_path / "g", *dubins_parts, task={"failure": "obstacle"})


def test_the_filter_is_a_pytree_and_a_jit_argument(saved):
    flt = load_filter(saved / "a")
    leaves, treedef = jax.tree_util.tree_flatten(flt)
    assert len(leaves) == len(jax.tree_util.tree_leaves(flt.params))
    obs, a = _obs(), jnp.array([0, 1, 2, 1])
    ref, _, ref_info = flt(flt.init(4), obs, a)
    calls = []

    @jax.jit
    def run(f, state, obs, a):
        calls.append(1)
        return f(state, obs, a)
    got, _, info = run(flt, flt.init(4), obs, a)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    np.testing.assert_allclose(np.asarray(info["q_task"]), np.asarray(ref_info["q_task"]), rtol=1e-6)
    bumped = jax.tree_util.tree_map(lambda x: x + 0.0, flt)      # new leaves, same statics: no recompile
    run(bumped, flt.init(4), obs, a)
    assert len(calls) == 1


def test_halt_is_a_named_action_that_cannot_be_used_as_an_index(dubins_parts):
    from unisafe_jax.filter import HALT_ACTION

    wm, u, value = dubins_parts
    flt = SafetyFilter.from_parts(wm, u, value)
    flt = SafetyFilter.from_parts(wm, u, value, dataclasses.replace(flt.config, epsilon=-1e30))   # HALT everywhere
    a, _, info = flt(flt.init(4), _obs(), jnp.array([0, 1, 2, 1]))
    assert np.asarray(info["halted"]).all() and (np.asarray(a) == HALT_ACTION).all()
    with pytest.raises(IndexError):
        np.arange(3)[int(a[0])]                                   # -1 would silently pick the last action
    assert not np.asarray(jax.nn.one_hot(a, 3)).any()              # its one-hot vector is all zeros
