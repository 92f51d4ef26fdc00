"""A safety filter on disk (manifest v2): every part tied to the others, checked on load.

    save_filter(DIR, world_model, uncertainty, value, task={"env": "dubins", "failure": "obstacle"},
                data=train_trajectories)
    flt = load_filter(DIR)                      # refuses anything that does not match the manifest
    check_task(flt, env="dubins", failure="obstacle")

``DIR/filter.json`` (format 2) records, besides the versions:

* ``parts``: for ``world_model``, ``uncertainty`` (or null) and ``value``, the directory, the SHA-256
  of its files (``sha256``: every file's relative path and bytes) and of its configuration
  (``config_sha256``: the configuration the loaded part carries). A part copied in from another
  filter or edited in place is refused, naming the part.
* ``obs_spec`` ({key: [shape, dtype]}), ``action_space`` ({kind: discrete / continuous, dim,
  num_actions}), ``filter_config`` (delta, epsilon, latch_halt; on_halt, fallback, latch_fallback, absent in older filters: "stop", "policy", false), ``uncertainty_method``, ``solver``,
  ``variant``, ``halt_hold_dims``;
* ``task``: {env, failure} the filter was trained for (null: not recorded) and
  ``data_fingerprint``: the SHA-256 of the training trajectories (null: not recorded).

Every field is required, typed and range-checked on load (``0 <= delta <= 1``, a finite
``epsilon``, ...), with errors naming the key; unknown keys are named too. A save writes a new
directory beside ``DIR`` and swaps it in with one rename (``renameat2(RENAME_EXCHANGE)``, where the
kernel has it): a save that fails or is killed leaves the previous filter loadable.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from unisafe_jax.filter import FALLBACKS, ON_HALT, FilterConfig, SafetyFilter
from unisafe_jax.io import _umask, replace_directory

MANIFEST = "filter.json"
FORMAT_VERSION = 2
PARTS = ("world_model", "uncertainty", "value")


# --- hashes ---------------------------------------------------------------------------------------

def _sha256_json(obj: Any) -> str:
    from unisafe_jax.io import to_jsonable

    text = json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def directory_sha256(directory) -> str:
    """SHA-256 of every file under ``directory``: sorted relative paths and their bytes."""
    d = Path(directory)
    h = hashlib.sha256()
    for p in sorted(x for x in d.rglob("*") if x.is_file()):
        rel = p.relative_to(d).as_posix()
        h.update(rel.encode() + b"\0")
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        h.update(b"\0")
    return h.hexdigest()


def trajectories_fingerprint(traj) -> str:
    """SHA-256 of a dataset's arrays (observations, actions, labels, lengths): which data a part saw."""
    h = hashlib.sha256()
    arrays = [("length", traj.length), ("action", traj.action), ("label", traj.label)]
    arrays += [(f"obs/{k}", traj.obs[k]) for k in sorted(traj.obs)]
    for name, x in arrays:
        x = np.ascontiguousarray(np.asarray(x))
        h.update(f"{name}:{x.dtype.str}:{x.shape}".encode())
        h.update(x.tobytes())
    return h.hexdigest()


def _non_default(cfg, as_dict=None) -> dict:
    """A configuration dataclass as a dict of the fields that differ from their defaults (fields
    without a default always kept): a field added later with a default leaves the hash of every
    configuration saved before it unchanged."""
    from unisafe_jax.io import to_jsonable

    d = dataclasses.asdict(cfg) if as_dict is None else as_dict
    out = {}
    for f in dataclasses.fields(cfg):
        if f.name not in d:
            continue
        if f.default is not dataclasses.MISSING and to_jsonable(getattr(cfg, f.name)) == to_jsonable(f.default):
            continue
        out[f.name] = d[f.name]
    return out


def part_config_sha256(name: str, part) -> str | None:
    """SHA-256 of the configuration a loaded part carries (None for a missing uncertainty); fields at
    their default values are left out (:func:`_non_default`)."""
    if part is None:
        return None
    if name == "world_model":
        from unisafe_jax.world_model.config import config_to_dict

        return _sha256_json(_non_default(part.config, config_to_dict(part.config)))
    if name == "uncertainty":
        cfg = part.model_config
        cfg = _non_default(cfg) if dataclasses.is_dataclass(cfg) else cfg
        if part.method == "ensemble_rssm":   # its "config" is the world model's: hashed with the world model
            cfg = None
        return _sha256_json({"method": part.method, "config": cfg, "epsilon_hat": part.epsilon_hat,
                             "score_scale": part.score_scale})
    if name == "value":
        return _sha256_json({"solver": part.solver, "config": _non_default(part.solver_config),
                             "variant": part.variant, "num_actions": part.num_actions, "action_dim": part.action_dim,
                             "epsilon": part.epsilon, "score_scale": part.score_scale, "kappa": part.kappa,
                             "ood_form": part.ood_form, "delta": part.delta})
    raise ValueError(f"unknown part {name!r}")


# --- the manifest's schema ------------------------------------------------------------------------

class ManifestError(ValueError):
    """A saved filter's manifest is malformed or does not match its parts."""


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _type_name(x) -> str:
    return {str: "a string", bool: "a boolean", type(None): "null", list: "a list", dict: "an object"}.get(
        type(x), type(x).__name__)


class _Checker:
    def __init__(self, where):
        self.where = where

    def fail(self, key, msg):
        raise ManifestError(f"{self.where}: {key}: {msg}")

    def obj(self, x, key, required: tuple, optional: tuple = ()) -> dict:
        if not isinstance(x, dict):
            self.fail(key, f"must be an object, got {_type_name(x)}")
        missing = [k for k in required if k not in x]
        if missing:
            self.fail(key, f"missing required key(s) {missing} (no defaults: re-save the filter with save_filter)")
        unknown = sorted(set(x) - set(required) - set(optional))
        if unknown:
            self.fail(key, f"unknown key(s) {unknown}; known: {sorted(required + optional)}")
        return x

    def num(self, x, key, lo=-math.inf, hi=math.inf) -> float:
        if not _is_num(x):
            self.fail(key, f"must be a number, got {_type_name(x)} {x!r}")
        if not math.isfinite(x):
            self.fail(key, f"must be finite, got {x!r}")
        if not lo <= x <= hi:
            self.fail(key, f"must lie in [{lo}, {hi}], got {x!r}")
        return float(x)

    def int_(self, x, key, lo=-math.inf, hi=math.inf) -> int:
        if not _is_int(x):
            self.fail(key, f"must be an integer, got {_type_name(x)} {x!r}")
        if not lo <= x <= hi:
            self.fail(key, f"must lie in [{lo}, {hi}], got {x!r}")
        return int(x)

    def str_(self, x, key, choices=None, nullable=False):
        if x is None and nullable:
            return None
        if not isinstance(x, str):
            self.fail(key, f"must be a string{' or null' if nullable else ''}, got {_type_name(x)} {x!r}")
        if choices is not None and x not in choices:
            self.fail(key, f"must be one of {sorted(choices)}, got {x!r}")
        return x

    def bool_(self, x, key) -> bool:
        if not isinstance(x, bool):
            self.fail(key, f"must be true or false, got {_type_name(x)} {x!r}")
        return x

    def sha(self, x, key, nullable=False):
        if x is None and nullable:
            return None
        if not (isinstance(x, str) and len(x) == 64 and all(c in "0123456789abcdef" for c in x)):
            self.fail(key, f"must be a 64-digit hex SHA-256, got {x!r}")
        return x


def validate_manifest(man: Any, where="filter.json") -> dict:
    """Check every field of a v2 manifest (types, ranges, required / unknown keys); ``ManifestError``
    naming the key. Returns the manifest."""
    c = _Checker(where)
    if not isinstance(man, dict):
        c.fail("manifest", f"must be an object, got {_type_name(man)}")
    ver = man.get("format_version")
    if ver != FORMAT_VERSION:
        hint = " (written before manifest v2: re-save it with save_filter)" if ver == 1 else ""
        c.fail("format_version", f"{ver!r} != {FORMAT_VERSION}, the version this code reads{hint}")
    c.obj(man, "manifest", ("format_version", "unisafe_jax_version", "jax_version", "obs_spec", "action_space",
                            "filter_config", "uncertainty_method", "solver", "variant", "halt_hold_dims", "task",
                            "data_fingerprint", "parts"))
    c.str_(man["unisafe_jax_version"], "unisafe_jax_version")
    c.str_(man["jax_version"], "jax_version")
    spec = man["obs_spec"]
    if not isinstance(spec, dict) or not spec:
        c.fail("obs_spec", f"must be a non-empty object {{key: [shape, dtype]}}, got {spec!r}")
    for k, v in spec.items():
        if not (isinstance(v, list) and len(v) == 2 and isinstance(v[0], list)
                and all(_is_int(d) and d >= 1 for d in v[0])):
            c.fail(f"obs_spec.{k}", f"must be [shape (positive integers), dtype], got {v!r}")
        c.str_(v[1], f"obs_spec.{k} dtype", choices=("uint8", "float32"))
    a = c.obj(man["action_space"], "action_space", ("kind", "dim", "num_actions"))
    kind = c.str_(a["kind"], "action_space.kind", choices=("discrete", "continuous"))
    dim = c.int_(a["dim"], "action_space.dim", 1)
    if kind == "discrete":
        c.int_(a["num_actions"], "action_space.num_actions", 2)
    elif a["num_actions"] is not None:
        c.fail("action_space.num_actions", f"must be null for continuous actions, got {a['num_actions']!r}")
    f = c.obj(man["filter_config"], "filter_config", ("delta", "epsilon", "latch_halt"),
              ("on_halt", "fallback", "latch_fallback"))
    c.num(f["delta"], "filter_config.delta", 0.0, 1.0)
    c.num(f["epsilon"], "filter_config.epsilon")
    c.bool_(f["latch_halt"], "filter_config.latch_halt")
    if "on_halt" in f:     # absent in filters saved before it existed: the default, "stop"
        c.str_(f["on_halt"], "filter_config.on_halt", choices=ON_HALT)
    if "fallback" in f:    # absent in filters saved before it existed: "policy" (pi_safe)
        c.str_(f["fallback"], "filter_config.fallback", choices=FALLBACKS)
    if "latch_fallback" in f:
        c.bool_(f["latch_fallback"], "filter_config.latch_fallback")
    c.str_(man["uncertainty_method"], "uncertainty_method", nullable=True)
    c.str_(man["solver"], "solver", choices=("ddqn", "sac"))
    if (man["solver"] == "ddqn") != (kind == "discrete"):
        c.fail("solver", f"{man['solver']!r} does not fit {kind} actions")
    c.str_(man["variant"], "variant")
    hold = man["halt_hold_dims"]
    if not isinstance(hold, list):
        c.fail("halt_hold_dims", f"must be a list of action dimensions, got {_type_name(hold)}")
    for i, d in enumerate(hold):
        c.int_(d, f"halt_hold_dims[{i}]", 0, dim - 1)
    if man["task"] is not None:
        t = c.obj(man["task"], "task", ("env", "failure"))
        c.str_(t["env"], "task.env")
        c.str_(t["failure"], "task.failure", nullable=True)
    c.sha(man["data_fingerprint"], "data_fingerprint", nullable=True)
    parts = c.obj(man["parts"], "parts", PARTS)
    for name in PARTS:
        p = parts[name]
        if p is None and name == "uncertainty":
            continue
        c.obj(p, f"parts.{name}", ("path", "sha256", "config_sha256"))
        c.str_(p["path"], f"parts.{name}.path")
        c.sha(p["sha256"], f"parts.{name}.sha256")
        c.sha(p["config_sha256"], f"parts.{name}.config_sha256")
    if (parts["uncertainty"] is None) != (man["uncertainty_method"] is None):
        c.fail("uncertainty_method", "must be null exactly when parts.uncertainty is null")
    return man


def _describe(flt: SafetyFilter) -> dict:
    """The manifest fields that follow from a built filter (compared with the saved ones on load)."""
    return {"obs_spec": {k: [list(shape), str(np.dtype(dtype))] for k, (shape, dtype) in flt.obs_spec.items()},
            "action_space": {"kind": "discrete" if flt.fns.discrete else "continuous", "dim": int(flt.action_dim),
                             "num_actions": int(flt.fns.num_actions) if flt.fns.discrete else None}}


def _check_task(task) -> dict | None:
    if task is None:
        return None
    if not isinstance(task, Mapping) or set(task) - {"env", "failure"} or "env" not in task:
        raise ValueError(f"task must be {{'env': str, 'failure': str | None}}, got {task!r}")
    t = {"env": task["env"], "failure": task.get("failure")}
    if not isinstance(t["env"], str) or not (t["failure"] is None or isinstance(t["failure"], str)):
        raise ValueError(f"task must be {{'env': str, 'failure': str | None}}, got {task!r}")
    return t


# --- save / load ----------------------------------------------------------------------------------

def save_filter(directory, world_model, uncertainty, value, config: FilterConfig | None = None,
                halt_hold_dims: tuple[int, ...] = (), *, task: Mapping | None = None, data=None,
                data_fingerprint: str | None = None) -> SafetyFilter:
    """Write a filter's parts (``world_model/``, ``uncertainty/``, ``value/``) and its v2 manifest
    (``filter.json``, see the module docstring) to ``directory``; returns the filter.

    task: ``{"env": "dubins", "failure": "obstacle"}``, the task the parts were trained for (checked by
    the example and the wrappers through :func:`check_task`). data: the training trajectories (their
    fingerprint is recorded), or ``data_fingerprint`` directly. The parts are written into a fresh
    directory beside ``directory`` and swapped in with one rename: a save that fails or is killed
    leaves the old filter as it was. An existing ``directory`` that is not a saved filter is refused."""
    from unisafe_jax.io import write_json

    task = _check_task(task)
    if data is not None:
        if data_fingerprint is not None:
            raise ValueError("pass data or data_fingerprint, not both")
        data_fingerprint = trajectories_fingerprint(data)
    flt = SafetyFilter.from_parts(world_model, uncertainty, value, config, halt_hold_dims)
    target = Path(directory).absolute()
    if target.exists() and not (target / MANIFEST).exists() and (not target.is_dir() or any(target.iterdir())):
        raise FileExistsError(f"{target}: exists and is not a saved filter; not replacing it")
    target.parent.mkdir(parents=True, exist_ok=True)
    for stale in target.parent.glob(f".{target.name}.new-*"):   # what killed saves left behind
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.new-", dir=target.parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        parts = {"world_model": world_model, "uncertainty": uncertainty, "value": value}
        record = {}
        for name, part in parts.items():
            if part is None:
                record[name] = None
                continue
            part.save(tmp / name)
            record[name] = {"path": name, "sha256": directory_sha256(tmp / name),
                            "config_sha256": part_config_sha256(name, part)}
        import jax

        import unisafe_jax
        man = {"format_version": FORMAT_VERSION, "unisafe_jax_version": unisafe_jax.__version__,
               "jax_version": jax.__version__, **_describe(flt),
               "filter_config": {"delta": float(flt.config.delta), "epsilon": float(flt.config.epsilon),
                                 "latch_halt": bool(flt.config.latch_halt), "on_halt": flt.config.on_halt,
                                 "fallback": flt.config.fallback, "latch_fallback": bool(flt.config.latch_fallback)},
               "uncertainty_method": None if uncertainty is None else uncertainty.method,
               "solver": value.solver, "variant": value.variant, "halt_hold_dims": [int(d) for d in halt_hold_dims],
               "task": task, "data_fingerprint": data_fingerprint, "parts": record}
        validate_manifest(man, tmp / MANIFEST)
        write_json(tmp / MANIFEST, man)
        replace_directory(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dataclasses.replace(flt, manifest=man)


def load_filter(directory, expect_obs_spec: Mapping[str, tuple] | None = None, *,
                verify_hashes: bool = True) -> SafetyFilter:
    """Rebuild a filter written by :func:`save_filter` -> :class:`~unisafe_jax.filter.SafetyFilter`
    (its ``manifest`` attribute holds ``filter.json``).

    Refused with a ``ValueError`` naming the key or the part: a malformed manifest (a missing, mistyped,
    out-of-range or unknown field), a part whose files or configuration do not hash to the manifest's
    (copied from another filter, edited), a part path outside ``directory``, parts that disagree with the
    manifest's observation spec or action space, and (``expect_obs_spec`` {key: (shape, dtype)}) an
    environment with other observations. ``verify_hashes=False`` skips hashing the part files (large
    filters); the configurations are still compared."""
    from unisafe_jax.io import read_json
    from unisafe_jax.reachability.api import SafetyValue
    from unisafe_jax.uncertainty import Uncertainty
    from unisafe_jax.world_model import WorldModel

    d = Path(directory).resolve()
    if not (d / MANIFEST).exists():
        raise FileNotFoundError(f"{d / MANIFEST}: missing; not a saved safety filter")
    where = d / MANIFEST
    man = validate_manifest(read_json(where), where)

    def part_dir(name):
        rec = man["parts"][name]
        if rec is None:
            return None
        p = (d / rec["path"]).resolve()
        if d not in p.parents:
            raise ManifestError(f"{where}: parts.{name}.path points outside the filter directory ({rec['path']!r})")
        if not p.is_dir():
            raise ManifestError(f"{where}: part {name!r} is missing ({p})")
        if verify_hashes and directory_sha256(p) != rec["sha256"]:
            raise ManifestError(f"{where}: part {name!r} ({p}) does not match the manifest's content hash: "
                                "it was replaced or edited after the filter was saved (copied from another run?)")
        return p

    dirs = {name: part_dir(name) for name in PARTS}
    wm = WorldModel.load(dirs["world_model"])
    u = Uncertainty.load(dirs["uncertainty"], world_model=wm) if dirs["uncertainty"] else None
    value = SafetyValue.load(dirs["value"])
    for name, part in (("world_model", wm), ("uncertainty", u), ("value", value)):
        if part is not None and part_config_sha256(name, part) != man["parts"][name]["config_sha256"]:
            raise ManifestError(f"{where}: part {name!r} has another configuration than the one the filter was "
                                "saved with (config_sha256 differs)")
    fc = man["filter_config"]
    cfg = FilterConfig(delta=float(fc["delta"]), epsilon=float(fc["epsilon"]), latch_halt=fc["latch_halt"],
                       on_halt=fc.get("on_halt", "stop"), fallback=fc.get("fallback", "policy"),
                       latch_fallback=fc.get("latch_fallback", False))
    flt = SafetyFilter.from_parts(wm, u, value, cfg, tuple(man["halt_hold_dims"]))
    got = _describe(flt)
    for k in ("obs_spec", "action_space"):
        if got[k] != man[k]:
            raise ManifestError(f"{where}: manifest {k} {man[k]!r} does not match the saved parts ({got[k]!r})")
    for k, want in (("uncertainty_method", None if u is None else u.method), ("solver", value.solver)):
        if man[k] != want:
            raise ManifestError(f"{where}: manifest {k} {man[k]!r} does not match the saved parts ({want!r})")
    if expect_obs_spec is not None:
        want = {k: [list(s), str(np.dtype(t))] for k, (s, t) in expect_obs_spec.items()}
        if want != man["obs_spec"]:
            raise ValueError(f"{d}: the filter observes {man['obs_spec']}, the environment gives {want}")
    return dataclasses.replace(flt, manifest=man)


def check_task(flt: SafetyFilter, env: str | None = None, failure: str | None = None, who: str = "filter") -> None:
    """``ValueError`` unless the filter's manifest records the task ``env`` / ``failure`` (a filter
    trained for the obstacle does not know the bands). A filter without a recorded task (built in
    memory, or saved without ``task=``) passes with a warning."""
    import warnings

    task = (flt.manifest or {}).get("task")
    if task is None:
        warnings.warn(f"{who}: the filter records no task; cannot check it was trained for "
                      f"env={env!r} failure={failure!r}", stacklevel=2)
        return
    if env is not None and task["env"] != env:
        raise ValueError(f"{who}: the filter was trained for env {task['env']!r}, this runs {env!r}")
    if failure is not None and task["failure"] != failure:
        raise ValueError(f"{who}: the filter was trained for failure set {task['failure']!r}, this environment's is "
                         f"{failure!r}; train a filter for it (experiments.dubins_* --out D leaves D/filter_unisafe)")


__all__ = ["save_filter", "load_filter", "check_task", "validate_manifest", "directory_sha256",
           "trajectories_fingerprint", "part_config_sha256", "replace_directory", "ManifestError",
           "MANIFEST", "FORMAT_VERSION"]
