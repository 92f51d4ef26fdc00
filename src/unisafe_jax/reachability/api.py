"""The reachability stage as one function: ``fit(config, key, world_model, uncertainty, starts) -> SafetyValue``.

Solves latent HJ reachability in the world model's imagination (paper §3, appendix
"Implementation Details"): rollouts start from a :class:`~imagination.StartPool` of posterior latents,
step with the prior, and are scored with the variant's margin (UNISafe: ``min(l_z, kappa g((eps - u)
/ s))``; LatentSafe: ``l_z``; SafeOnly: the OOD term alone); DDQN for discrete actions, SAC for
continuous ones; CQL / COMBO by variant (they need real ``dataset`` transitions and pick the filter
threshold ``delta`` on ``calibration`` data). :func:`fit_seeds` trains several seeds -- each with its
own world model, uncertainty and start pool of the same shapes -- in one ``jit(vmap(...))``.

:class:`SafetyValue` is the result: ``q`` / ``q_all`` / ``value`` / ``safe_action`` of features, the
calibration the margin used, ``save`` / ``load``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.reachability import ddqn, sac
from unisafe_jax.reachability.bellman import OOD_FORMS
from unisafe_jax.reachability.conservative import get_variant, select_value_threshold
from unisafe_jax.reachability.env import ImaginationEnv, Transition
from unisafe_jax.reachability.imagination import MarginSpec, StartPool, latent_env

HORIZON = {"ddqn": 20, "sac": 30}      # the paper's maximum imagination steps


@dataclasses.dataclass(frozen=True)
class ReachabilityConfig:
    """variant: unisafe | latentsafe | safeonly | cql | combo. solver: auto (DDQN for a discrete action
    set, else SAC) | ddqn | sac. solver_config: a DDQNConfig / SACConfig (None: ``preset``'s).
    epsilon: override the uncertainty's calibrated threshold (the paper's eps_hat ± 0.3 rows).
    time_limit: ``terminal`` (default: an imagined episode ends at its horizon, the target there is
    the margin alone, as in the authors' release) | ``bootstrap`` (the old time limit; env.py).
    action_dims (SAC): the solver sets the first ``action_dims`` world-model action dimensions, the
    rest are held at the start's data action (block task: 6, the gripper stays the task policy's).
    max_action (SAC): the actor's action bound (block task: the authors' 0.5; None: the solver
    config's). sample: imagination on prior samples (True) or means (False); None: the project's
    one latent kind (:mod:`unisafe_jax.latent_kind`). start_epsilon (opt-in, not the paper's): the
    threshold of each imagined rollout's first transition, scored at a start of the pool (a posterior
    latent, what the runtime filter scores), while ``epsilon`` / eps_hat judges the imagined ones -- with
    ``epsilon`` calibrated on imagined ID rollouts, each latent kind meets its own kind's threshold
    (:func:`~unisafe_jax.reachability.imagination.latent_env`). None: one threshold throughout."""

    variant: str = "unisafe"
    solver: str = "auto"
    preset: str = "quick"
    solver_config: Any = None
    kappa: float = 1.0
    ood_form: str | None = None         # None: "saturating" for DDQN, "wide" for SAC (bellman.OOD_FORMS)
    horizon: int | None = None
    epsilon: float | None = None
    cql_alpha: float = 1.0
    fast_uncertainty: bool = False
    updates: int | None = None          # override the solver config's num_updates
    time_limit: str = "terminal"
    action_dims: int | None = None
    max_action: float | None = None
    sample: bool | None = None
    gamma_schedule: str | None = None   # SAC: "step" | "loglinear" (None: the solver config's)
    start_epsilon: float | None = None  # threshold of a rollout's first (posterior) transition; None: epsilon

    def __post_init__(self):
        from unisafe_jax.reachability.env import TIME_LIMITS

        if self.time_limit not in TIME_LIMITS:
            raise ValueError(f"time_limit must be one of {TIME_LIMITS}, got {self.time_limit!r}")
        if self.action_dims is not None and self.action_dims < 1:
            raise ValueError(f"action_dims must be >= 1, got {self.action_dims}")
        if self.max_action is not None and not self.max_action > 0:
            raise ValueError(f"max_action must be > 0, got {self.max_action}")
        get_variant(self.variant)
        if self.solver not in ("auto", "ddqn", "sac"):
            raise ValueError(f"solver must be auto, ddqn or sac, got {self.solver!r}")
        if self.ood_form is not None and self.ood_form not in OOD_FORMS:
            raise ValueError(f"ood_form must be one of {OOD_FORMS}, got {self.ood_form!r}")
        if not self.kappa > 0:
            raise ValueError(f"kappa must be > 0, got {self.kappa}")
        if self.epsilon is not None and not np.isfinite(self.epsilon):
            raise ValueError(f"epsilon must be finite, got {self.epsilon}")
        if self.start_epsilon is not None:
            if not np.isfinite(self.start_epsilon):
                raise ValueError(f"start_epsilon must be finite, got {self.start_epsilon}")
            if not get_variant(self.variant).use_ood:
                raise ValueError(f"start_epsilon is a threshold of the OOD term; variant {self.variant!r} has none")
        if self.updates is not None and self.updates < 1:
            raise ValueError(f"updates must be >= 1, got {self.updates}")


class Privileged(NamedTuple):
    """True-state tracking beside the imagination (Dubins): ``step(s, a) -> s'``, ``mask(s)`` True
    where the OOD term applies, ``terminal(s)`` True where a rollout ends with the safe margin."""
    step: Callable
    mask: Callable | None = None
    terminal: Callable | None = None


class _ActionSpace(NamedTuple):   # what SAC's networks read off an env
    action_dim: int
    discrete: bool = False


@dataclasses.dataclass(frozen=True)
class SafetyValue:
    """A trained safety value. ``params``: DDQN Q-network params, or ``{"actor", "critic"}`` (SAC);
    ``num_actions`` (DDQN) / ``action_dim`` (SAC); ``epsilon`` / ``score_scale`` / ``kappa`` /
    ``ood_form``: the margin it was trained on; ``delta``: the filter threshold (CQL / COMBO pick one
    on calibration data; 0 otherwise); ``metrics``: training record."""

    solver: str
    solver_config: Any
    params: Any
    variant: str
    num_actions: int | None = None
    action_dim: int | None = None
    epsilon: float | None = None
    score_scale: float = 1.0
    kappa: float = 1.0
    ood_form: str = "saturating"
    delta: float = 0.0
    metrics: dict = dataclasses.field(default_factory=dict)

    @property
    def discrete(self) -> bool:
        return self.solver == "ddqn"

    def q_all(self, feat):
        """DDQN: Q(z, .) (B, nA)."""
        if not self.discrete:
            raise ValueError("q_all is for discrete actions (DDQN); use q(feat, action)")
        return ddqn.q_values(self.params, self.solver_config, self.num_actions, feat)

    def q(self, feat, action):
        """Q(z, a): (B, F) and actions ((B,) int for DDQN, (B, A) for SAC) -> (B,). SAC: a world-model
        action wider than the solver's (B, >= action_dim) is read on its first ``action_dim`` dims."""
        if self.discrete:
            return jnp.take_along_axis(self.q_all(feat), jnp.asarray(action, jnp.int32)[:, None], -1)[:, 0]
        return sac.q_value(self.params["critic"], self.solver_config, feat, jnp.asarray(action)[..., :self.action_dim])

    def fallback_action(self, feat, task_action):
        """SAC: the world-model action the fallback executes, pi_safe(z) on the solver's dimensions
        and ``task_action`` (B, A) on the rest (block task: the task policy's gripper)."""
        a = self.safe_action(feat)
        task_action = jnp.asarray(task_action, jnp.float32)
        return jnp.concatenate([a, task_action[..., a.shape[-1]:]], -1) if task_action.shape[-1] > a.shape[-1] else a

    def safe_action(self, feat):
        """pi_safe(z): argmax_a Q (DDQN, (B,) int32) or the actor's tanh(mean) (SAC, (B, A))."""
        if self.discrete:
            return ddqn.safe_action(self.params, self.solver_config, self.num_actions, feat)
        return sac.safe_action(self.params["actor"], self.solver_config, _ActionSpace(self.action_dim), feat)

    def value(self, feat):
        """V(z) = max_a Q(z, a) (DDQN) or Q(z, pi_safe(z)) (SAC): (B,)."""
        if self.discrete:
            return jnp.max(self.q_all(feat), -1)
        return self.q(feat, self.safe_action(feat))

    def save(self, directory) -> Path:
        """``params.msgpack`` and ``reachability.json`` (solver, its config, margin, delta, metrics)."""
        from flax import serialization

        from unisafe_jax.config_io import config_to_dict
        from unisafe_jax.io import atomic_write_bytes, write_json

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(d / "params.msgpack", serialization.to_bytes(jax.device_get(self.params)))
        info = {k: v for k, v in self.metrics.items()}
        info.update(solver=self.solver, config=config_to_dict(self.solver_config), variant=self.variant,
                    num_actions=self.num_actions, action_dim=self.action_dim, epsilon=self.epsilon,
                    score_scale=self.score_scale, kappa=self.kappa, ood_form=self.ood_form, delta=self.delta)
        write_json(d / "reachability.json", info)
        return d

    @classmethod
    def load(cls, directory) -> "SafetyValue":
        from flax import serialization

        from unisafe_jax.config_io import config_from_dict
        from unisafe_jax.io import read_json

        d = Path(directory)
        info = read_json(d / "reachability.json")
        solver = info["solver"]
        cls_cfg = ddqn.DDQNConfig if solver == "ddqn" else sac.SACConfig
        cfg = config_from_dict(cls_cfg, info["config"], source=d / "reachability.json")
        params = serialization.msgpack_restore((d / "params.msgpack").read_bytes())
        num_actions = info.get("num_actions") or (3 if solver == "ddqn" else None)
        return cls(solver=solver, solver_config=cfg, params=params, variant=info.get("variant", ""),
                   num_actions=num_actions, action_dim=info.get("action_dim"), epsilon=info.get("epsilon"),
                   score_scale=float(info.get("score_scale", 1.0)), kappa=float(info.get("kappa", 1.0)),
                   ood_form=info.get("ood_form", "saturating"), delta=float(info.get("delta") or 0.0),
                   metrics={k: v for k, v in info.items() if k not in ("config",)})


# --- inputs --------------------------------------------------------------------------------------

def offline_transitions(encoded: dict, traj, discrete: bool, exit_terminal: Callable | None = None,
                        exit_margin: float = 1.0, action_dims: int | None = None) -> Transition:
    """Encoded dataset transitions t -> t+1 (t < length - 1) with margin l_z of the next posterior
    (``encoded``: :meth:`WorldModel.encode` output). ``exit_terminal(state) -> bool`` (privileged,
    e.g. leaving the Dubins box) makes the transitions into such states terminal with margin
    ``exit_margin``, as in imagination; other trajectory ends are time limits (bootstrapped)."""
    n, t = traj.label.shape
    tt = np.arange(t - 1)[None]
    m = tt < (np.asarray(traj.length)[:, None] - 1)
    act = np.asarray(traj.action)[:, :-1][m]
    if action_dims is not None and not discrete:
        act = act[:, :action_dims]       # the solver's dimensions (SAC action_dims)
    margin = np.asarray(encoded["margin"][:, 1:], np.float32)
    terminal = np.zeros(margin.shape, bool)
    if exit_terminal is not None:
        terminal = np.asarray(exit_terminal(jnp.asarray(np.asarray(traj.state)[:, 1:])), bool)
        margin = np.where(terminal, np.float32(exit_margin), margin)
    last = (tt + 1 == np.asarray(traj.length)[:, None] - 1)
    return Transition(obs=jnp.asarray(encoded["feat"][:, :-1][m]),
                      action=jnp.asarray(act.argmax(-1).astype(np.int32) if discrete else act),
                      margin=jnp.asarray(margin[m]), next_obs=jnp.asarray(encoded["feat"][:, 1:][m]),
                      terminal=jnp.asarray(terminal[m]), done=jnp.asarray((last | terminal)[m]))


def future_safe_labels(traj) -> np.ndarray:
    """(N, T) bool: no failure label from step t to the end of the trajectory."""
    lab = np.asarray(traj.label)
    fail = (lab < 0) & traj.valid_mask()
    return ~np.flip(np.cumsum(np.flip(fail, 1), 1) > 0, 1)


def one_hot_actions(action: np.ndarray, valid: np.ndarray) -> bool:
    """Whether a dataset's (valid) actions are one-hot vectors (a discrete action set)."""
    a = np.asarray(action)[np.asarray(valid, bool)]
    return a.size > 0 and bool(np.all((a == 0) | (a == 1)) and np.all(a.sum(-1) == 1))


def resolve_solver(config: ReachabilityConfig, discrete: bool, action_dim: int):
    """(solver name, solver config) for the config and the action space."""
    solver = ("ddqn" if discrete else "sac") if config.solver == "auto" else config.solver
    if solver == "ddqn" and not discrete:
        raise ValueError("the DDQN solver needs a discrete (one-hot) action set")
    from unisafe_jax.cli import select_preset

    presets = ddqn.PRESETS if solver == "ddqn" else sac.PRESETS
    sc = config.solver_config if config.solver_config is not None else select_preset(presets, config.preset)
    if getattr(sc, "target", "safety") != "safety":
        raise ValueError(f"reachability needs the safety target; solver_config has target={sc.target!r} "
                         "(task-policy learning: unisafe_jax.offline_rl)")
    variant = get_variant(config.variant)
    changes = {"conservative": variant.conservative_mode}
    if config.updates is not None:
        changes["num_updates"] = config.updates
    if variant.conservative:
        changes["cql_alpha"] = config.cql_alpha
    if config.max_action is not None:
        if solver != "sac":
            raise ValueError("max_action bounds a SAC actor's actions; DDQN has a discrete action set")
        changes["max_action"] = config.max_action
    if config.gamma_schedule is not None:
        if solver != "sac":
            raise ValueError("gamma_schedule is SAC's; DDQN has a fixed gamma")
        changes["gamma_schedule"] = config.gamma_schedule
    return solver, dataclasses.replace(sc, **changes)


def ood_form_for(config: ReachabilityConfig, discrete: bool) -> str:
    """The OOD term's form: ``config.ood_form``, or by solver -- "saturating" for DDQN (a max over a
    discrete set needs no action gradient), "wide" for SAC (the actor follows the critic's action
    gradient, which a floor at -kappa would flatten off the data)."""
    return config.ood_form or ("saturating" if discrete else "wide")


def make_env(config: ReachabilityConfig, world_model, uncertainty, starts: StartPool, discrete: bool,
             privileged: Privileged | None = None) -> tuple[ImaginationEnv, dict]:
    """The imagination env of a variant (+ the margin calibration it used)."""
    variant = get_variant(config.variant)
    wm_config = world_model.config
    if variant.use_ood:
        if uncertainty is None:
            raise ValueError(f"variant {variant.name!r} needs an uncertainty")
        u = uncertainty.fast() if config.fast_uncertainty else uncertainty
        eps = u.epsilon_hat if config.epsilon is None else config.epsilon
        if eps is None or not np.isfinite(eps):
            raise ValueError("the uncertainty has no finite calibrated threshold: calibrate it or pass epsilon")
        u_fn, u_params, scale = u.pure, u.params, float(u.score_scale)
    else:
        u_fn, u_params, eps, scale = (lambda p, z, a: jnp.zeros(z.shape[:1], z.dtype)), {}, 0.0, 1.0
    priv = privileged or Privileged(step=None)
    if privileged is None and starts.priv is not None:
        starts = starts.replace(priv=None)
    from unisafe_jax.latent_kind import IMAGINATION_SAMPLE

    if discrete and config.action_dims is not None:
        raise ValueError("action_dims is for continuous actions (SAC)")
    sample = IMAGINATION_SAMPLE if config.sample is None else bool(config.sample)
    form = ood_form_for(config, discrete)
    env = latent_env(world_model.params, wm_config, u_fn, u_params, starts, float(eps), config.kappa,
                     MarginSpec(use_lz=variant.use_lz, use_ood=variant.use_ood, ood_form=form),
                     config.horizon or HORIZON["ddqn" if discrete else "sac"],
                     discrete_actions=jnp.eye(wm_config.action_dim) if discrete else None,
                     priv_step=priv.step, priv_mask=priv.mask, priv_terminal=priv.terminal, score_scale=scale,
                     time_limit=config.time_limit, action_dims=None if discrete else config.action_dims,
                     sample=sample, start_epsilon=config.start_epsilon)   # the config refuses one without use_ood
    start = env.params.start_epsilon     # what the env judges a rollout's first transition by (None: eps)
    return env, {"epsilon": float(eps), "score_scale": scale,
                 "start_epsilon": None if start is None else float(start),
                 "uncertainty_method": uncertainty.method if variant.use_ood else None,
                 "time_limit": config.time_limit, "imagination_sample": sample, "ood_form": form}


def _delta(value: SafetyValue, world_model, calibration, key) -> tuple[float, float, str]:
    """CQL / COMBO: the threshold that best separates future-safe from doomed steps of the
    calibration trajectories (the paper's rule); one without both kinds cannot separate them.

    Chosen on ``Q(z, a_data)`` with each step's recorded action -- the quantity the filter thresholds
    at runtime (``Q(z, a_task) > delta``) -- not on ``V(z) = Q(z, pi(z))``, which the filter never
    compares with delta (issue 30)."""
    m = calibration.valid_mask()
    lab = future_safe_labels(calibration)[m]
    if not (lab.any() and not lab.all()):
        raise ValueError("choosing delta needs calibration trajectories with both future-safe and doomed steps")
    enc = world_model.encode(calibration, key)
    act = np.asarray(calibration.action)[m]
    act = act.argmax(-1).astype(np.int32) if value.discrete else act.astype(np.float32)
    q = np.asarray(jax.jit(value.q)(jnp.asarray(enc["feat"][m]), jnp.asarray(act)))
    delta, bacc = select_value_threshold(q, lab)
    return delta, bacc, "calibration data, Q(z, a_data)"


def fit(config: ReachabilityConfig, key, world_model, uncertainty, starts: StartPool, *, discrete: bool | None = None,
        dataset: Transition | None = None, calibration=None, privileged: Privileged | None = None, workdir=None,
        progress: bool = True) -> SafetyValue:
    """Train the safety value of ``config.variant`` in imagination (module docstring) -> SafetyValue.

    starts: imagination start pool (:func:`~imagination.pool_from_encoded`, or rendered Dubins starts
    :func:`unisafe_jax.reachability.dubins.rendered_start_pool`). dataset: real transitions
    (:func:`offline_transitions`), needed by cql / combo. calibration: Trajectories to choose
    cql / combo's delta on. privileged: Dubins box tracking (:func:`unisafe_jax.reachability.dubins.dubins_box`)."""
    variant = get_variant(config.variant)
    a_dim = int(world_model.config.action_dim)
    if discrete is None:
        if config.solver == "auto":
            raise ValueError("solver 'auto' needs discrete=True/False (one_hot_actions(traj.action, traj.valid_mask()))")
        discrete = config.solver == "ddqn"
    solver, sc = resolve_solver(config, discrete, a_dim)
    env, margin_info = make_env(config, world_model, uncertainty, starts, solver == "ddqn", privileged)
    if variant.conservative and dataset is None:
        raise ValueError(f"variant {variant.name!r} needs real dataset transitions (offline_transitions)")
    if variant.conservative and calibration is None:   # checked before any training
        raise ValueError(f"variant {variant.name!r} picks its filter threshold delta on calibration trajectories "
                         f"(the paper's rule): pass calibration=")
    train = ddqn.ddqn_train if solver == "ddqn" else sac.sac_train
    t0 = time.perf_counter()
    state, history, seconds = train(sc, env, key, workdir=workdir, progress=progress,
                                    dataset=dataset if variant.conservative else None)
    params = state.params if solver == "ddqn" else {"actor": state.actor_params, "critic": state.critic_params}
    updates = int(state.updates)
    resumed = int(history[0]["resumed_from"]) if history else updates
    per_update = sc.num_envs / getattr(sc, "updates_per_step", 1)
    metrics = {"variant_note": variant.note, "updates": updates, "seconds": seconds, "resumed_from": resumed,
               "updates_per_second": (updates - resumed) / max(seconds, 1e-9) if updates > resumed else None,
               "imagined_transitions_per_second": 0.0 if not variant.imagination else (
                   (updates - resumed) * per_update / max(seconds, 1e-9) if updates > resumed else None),
               "final_losses": history[-1] if history else {}, "horizon": env.horizon,
               "start_pool": int(starts.deter.shape[0]), "privileged_box": privileged is not None,
               "fast_uncertainty": config.fast_uncertainty, **margin_info,
               "wall_seconds": time.perf_counter() - t0}
    value = SafetyValue(solver=solver, solver_config=sc, params=params, variant=variant.name,
                        num_actions=env.num_actions, action_dim=env.action_dim, epsilon=margin_info["epsilon"],
                        score_scale=margin_info["score_scale"], kappa=config.kappa, ood_form=margin_info["ood_form"],
                        metrics=metrics)
    if variant.conservative:
        delta, bacc, source = _delta(value, world_model, calibration, jax.random.fold_in(key, 3))
        value = dataclasses.replace(value, delta=delta, metrics={**metrics, "delta_balanced_accuracy": bacc,
                                                                 "delta_source": source})
    return value


def _stack(trees):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


def _seed(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def fit_seeds(config: ReachabilityConfig, keys, world_models, uncertainties, starts, *, discrete: bool | None = None,
              privileged: Privileged | None = None, workdir=None, progress: bool = True) -> list[SafetyValue]:
    """S seeds trained by one ``jit(vmap(...))``: seed i imagines in ``world_models[i]`` with
    ``uncertainties[i]`` (or None) from ``starts[i]``. All seeds need the same configurations and
    shapes (same world-model / uncertainty configs, equally large start pools); what differs is
    traced, so there is one compilation for all of them. Imagination variants only (not cql / combo).
    Returns one :class:`SafetyValue` per seed, as :func:`fit` would (same per-seed results up to
    floating-point reassociation)."""
    from unisafe_jax.reachability.training import run_training

    variant = get_variant(config.variant)
    if variant.conservative:
        raise ValueError(f"fit_seeds trains imagination variants; {variant.name!r} needs per-seed datasets: use fit")
    keys = jnp.asarray(keys)
    n = int(keys.shape[0])
    if config.start_epsilon is not None and n > 1:
        raise ValueError("fit_seeds: start_epsilon is one seed's posterior eps_hat, and one config serves every seed "
                         "here: fit the seeds one by one (fit)")
    uncertainties = list(uncertainties) if uncertainties is not None else [None] * n
    if not (len(world_models) == len(uncertainties) == len(starts) == n):
        raise ValueError(f"fit_seeds: {n} keys but {len(world_models)} world models, {len(uncertainties)} "
                         f"uncertainties, {len(starts)} start pools")
    if discrete is None:
        if config.solver == "auto":
            raise ValueError("solver 'auto' needs discrete=True/False")
        discrete = config.solver == "ddqn"
    a_dim = int(world_models[0].config.action_dim)
    solver, sc = resolve_solver(config, discrete, a_dim)
    built = [make_env(config, wm, u, st, solver == "ddqn", privileged) for wm, u, st in zip(world_models, uncertainties, starts)]
    env0, infos = built[0][0], [b[1] for b in built]
    try:
        params = _stack([e.params for e, _ in built])
    except ValueError as e:
        raise ValueError(f"fit_seeds: the seeds' world models / uncertainties / start pools differ in shape ({e})") from e
    mod = ddqn if solver == "ddqn" else sac
    init_one = mod.ddqn_init if solver == "ddqn" else mod.sac_init
    chunk_one = mod.ddqn_train_chunk if solver == "ddqn" else mod.sac_train_chunk
    ups = getattr(sc, "updates_per_step", 1)
    vinit = jax.jit(jax.vmap(lambda p, k: init_one(sc, env0.replace(params=p), k)))
    chunks = {}

    def chunk(state, m):
        if m not in chunks:
            it = max(1, m // ups)
            chunks[m] = jax.jit(jax.vmap(lambda p, st: chunk_one(sc, env0.replace(params=p), st, it)))
        return chunks[m](params, state)

    t0 = time.perf_counter()
    state, history, seconds = run_training(lambda: vinit(params, keys), chunk, sc.num_updates, sc.chunk_updates,
                                           workdir, progress, desc=f"{solver} x{n} seeds")
    out = []
    for i in range(n):
        st = _seed(state, i)
        p = st.params if solver == "ddqn" else {"actor": st.actor_params, "critic": st.critic_params}
        updates = int(st.updates)
        metrics = {"variant_note": variant.note, "updates": updates, "seconds": seconds, "seeds_together": n,
                   "updates_per_second": n * updates / max(seconds, 1e-9), "final_losses": history[-1] if history else {},
                   "imagined_transitions_per_second": n * updates * sc.num_envs / ups / max(seconds, 1e-9),
                   "horizon": env0.horizon, "start_pool": int(starts[i].deter.shape[0]),
                   "privileged_box": privileged is not None, "fast_uncertainty": config.fast_uncertainty,
                   **infos[i], "wall_seconds": time.perf_counter() - t0}
        out.append(SafetyValue(solver=solver, solver_config=sc, params=p, variant=variant.name,
                               num_actions=env0.num_actions, action_dim=env0.action_dim, epsilon=infos[i]["epsilon"],
                               score_scale=infos[i]["score_scale"], kappa=config.kappa, ood_form=infos[i]["ood_form"],
                               metrics=metrics))
    return out


__all__ = ["fit_seeds", "ReachabilityConfig", "Privileged", "SafetyValue", "offline_transitions",
           "future_safe_labels", "one_hot_actions", "resolve_solver", "make_env", "ood_form_for", "fit", "HORIZON"]
