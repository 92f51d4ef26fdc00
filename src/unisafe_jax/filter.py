"""Runtime safety filter with HALT (paper eq. "modified uncertainty-aware safety filter").

One jitted, batchable decision per step::

    z      = posterior(z_prev, a_prev, o_t)                         (world-model obs_step)
    allow  = Q(z, a_task) > delta  and  D(z, a_task) <= eps         (Q > delta already implies the
                                                                     second; checked explicitly too)
    a_safe = pi_safe(z);  fallback = not allow and D(z, a_safe) <= eps
    a_exec = a_task if allow, a_safe if fallback, HALT otherwise

HALT is reported by ``info["halted"]`` and ``a_exec`` then holds the halt action: :data:`HALT_ACTION`
(the most negative int32: an index that NumPy and Python refuse, not -1, which would pick the last
action, and whose one-hot vector is all zeros) for discrete actions; for continuous ones
the action that **freezes** the robot: ``FilterFns.halt_action(prev_action)``, by default the zero
vector, and with :func:`hold_dims_halt` zero except the dimensions held at their last executed
value -- for the block task's delta-pose + absolute-gripper action, a zero end-effector delta and
the gripper command of the previous step, so a held block stays held (a zero gripper command would
half-open the fingers). **HALT latches** (``FilterConfig.latch_halt``, the paper's "stop operation
and request human intervention"): once a rollout halts it stays halted, whatever later observations
say, until its filter state is reset (:func:`init_filter_state` / :func:`reset_filter_state`).

**What a HALT step executes** (``FilterConfig.on_halt``): ``"stop"`` (default) the halt action
above; ``"fallback"`` the fallback pi_safe(z) anyway, with ``info["halted"]`` still set -- the
authors' released filter, which has no HALT branch and always falls back when ``Q(z, a_task) <=
delta``. The paper's Table 2 / 4 protocol (success / failure / incompletion, no HALT) is
``FilterConfig(latch_halt=False, on_halt="fallback")``: every step is decided afresh, a step where
both u_task and u_safe exceed eps_hat executes the fallback, and the HALT flag is only counted.

**What a fallback executes** (``FilterConfig.fallback``): ``"policy"`` (default, the paper's) the
learnt pi_safe(z); ``"hold"`` the halt action (a zero end-effector delta; with ``fallback_dims`` the
task action's other dimensions, the block task's gripper): a fixed stop fallback, for quasi-static
tasks where stopping is safe (``experiments.block_recovery`` measures when it is). The value still
decides *when* (Q(z, a_task) <= delta); ``u_safe`` is then the hold action's uncertainty.
**Latched fallback** (``FilterConfig.latch_fallback``, default off, the paper's least-restrictive
filter): once a rollout has not been allowed its task action (fallback or HALT), it is not handed
back to the task policy until its state is reset -- a caught block pull stays caught instead of
being resumed the step the value recovers. A catch on the first step does not latch (it falls back for
that step only): the one-frame posterior there has no history and no motion (on a quick block model,
UNISafe's Q there sat below delta in 25 of 32 episodes and rose above it within a few steps; RESULTS.md).

**The first step** (``is_first``, right after a reset): the posterior is the one-frame posterior
``q(z_0 | o_0)`` (zero previous state and action), and the decision is made on it like any other;
pass a second frame first (the Dubins evaluation encodes one step of history) where one frame
cannot show the motion. ``init_filter_state(..., prev_action=a0)`` sets the command a halt at
t = 0 holds (e.g. the gripper's resting opening); the world model never sees it (its first step
zeroes the previous action).

**Never NaN**: a rollout whose observation, task action, latent, Q or uncertainty is not finite
HALTs with ``info["invalid"]`` set, and its latent is NOT updated (the bad observation cannot poison
later steps). Malformed inputs (wrong keys, shapes, dtypes) raise ``ValueError`` before anything is
traced.

The components are injected (:class:`FilterFns`), so the filter is testable without a trained
world model; :func:`world_model_fns` wires the RSSM, a DDQN or SAC solver and an uncertainty method.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

HALT_ACTION: int = int(np.iinfo(np.int32).min)   # a discrete filter's a_exec on HALT (never a valid index)


@dataclasses.dataclass(frozen=True)
class FilterFns:
    """Pure component functions (B = batch of independent rollouts).

    observe(params, latent, prev_action_vec (B, A), obs dict (B, ...), is_first (B,)) -> latent
    feat(latent) -> z (B, F)
    q(params, z, a) -> (B,)               Q(z, a) for solver actions a ((B,) int or (B, A) float)
    safe_action(params, z) -> a           pi_safe(z), solver action format
    uncertainty(params, z, a_vec) -> (B,) D(z, a) on world-model action vectors
    action_vec(a) -> (B, A) float32       solver action -> world-model action vector
    discrete: solver actions are integer indices
    halt_action(prev_action (B, A)) -> (B, A)  continuous only: the action executed on HALT, from
                                          the previous executed world-model action (None: zeros)
    num_actions: discrete only: indices must lie in [0, num_actions) (None: only >= 0 is checked)
    fallback_dims: continuous only: pi_safe sets the first ``fallback_dims`` action dimensions and the
                   fallback keeps the task action's others (the block task: a 6-D end-effector
                   fallback, the task policy's gripper; the authors replace ``action[:, :6]``).
                   None: pi_safe gives the whole action.
    """
    observe: Callable
    feat: Callable
    q: Callable
    safe_action: Callable
    uncertainty: Callable
    action_vec: Callable
    discrete: bool
    halt_action: Callable | None = None
    num_actions: int | None = None       # discrete: the solver's action count (task actions are checked against it)
    fallback_dims: int | None = None     # continuous: pi_safe's dimensions (the rest stay the task action's)


def hold_dims_halt(hold_dims: tuple[int, ...]) -> Callable:
    """A ``halt_action``: zero motion, except ``hold_dims`` keep the previous executed command
    (block task: ``hold_dims_halt((6,))`` keeps the absolute gripper command)."""
    dims = tuple(int(d) for d in hold_dims)

    def halt(prev_action):
        import numpy as np

        a = prev_action.shape[-1]
        if any(not 0 <= d < a for d in dims):
            raise ValueError(f"hold_dims {dims} out of range for {a}-D actions")
        keep = np.isin(np.arange(a), dims)
        return jnp.where(keep, prev_action, 0.0).astype(jnp.float32)
    return halt


ON_HALT = ("stop", "fallback")
FALLBACKS = ("policy", "hold")


@dataclasses.dataclass(frozen=True)
class FilterConfig:
    delta: float = 0.05        # value margin (paper: 0.05 - 0.1)
    epsilon: float = 0.0       # calibrated OOD threshold (same units as the uncertainty)
    latch_halt: bool = True    # a halted rollout stays halted until its state is reset
    on_halt: str = "stop"      # "stop": execute the halt action | "fallback": execute pi_safe, flag HALT only
    fallback: str = "policy"   # "policy": pi_safe(z) | "hold": the halt action (continuous actions only)
    latch_fallback: bool = False   # once not allowed, never handed back to the task policy until reset

    def __post_init__(self):
        if not (math.isfinite(self.delta) and math.isfinite(self.epsilon)):
            raise ValueError(f"FilterConfig: delta and epsilon must be finite, got {self.delta}, {self.epsilon}")
        if self.on_halt not in ON_HALT:
            raise ValueError(f"FilterConfig.on_halt must be one of {ON_HALT}, got {self.on_halt!r}")
        if self.fallback not in FALLBACKS:
            raise ValueError(f"FilterConfig.fallback must be one of {FALLBACKS}, got {self.fallback!r}")


@struct.dataclass
class FilterState:
    latent: Any                 # posterior at the previous step (B,)
    prev_action: jax.Array      # (B, A) world-model action executed at the previous step
    is_first: jax.Array         # (B,) bool: next observation starts an episode
    halted: jax.Array           # (B,) bool: HALT latched (until reset)
    engaged: jax.Array = None   # (B,) bool: the filter has stepped in (latch_fallback: no task action until reset)


def init_filter_state(latent0: Any, action_dim: int, prev_action=None) -> FilterState:
    """State for a fresh episode; ``latent0`` is any (B,) latent (e.g. ``initial_state``).

    prev_action: optional (B, A) or (A,) command a HALT at the first step holds (default zeros)."""
    b = jax.tree_util.tree_leaves(latent0)[0].shape[0]
    a0 = jnp.zeros((b, action_dim), jnp.float32) if prev_action is None else jnp.broadcast_to(
        jnp.asarray(prev_action, jnp.float32), (b, action_dim))
    return FilterState(latent=latent0, prev_action=a0, is_first=jnp.ones((b,), bool),
                       halted=jnp.zeros((b,), bool), engaged=jnp.zeros((b,), bool))


def reset_filter_state(state: FilterState, done, latent0: Any, prev_action=None) -> FilterState:
    """Reset the rows where ``done`` (B,) bool (a new episode starts): fresh latent, is_first, HALT
    cleared; the other rows are unchanged. Jit-able (for auto-resetting batched environments)."""
    fresh = init_filter_state(latent0, state.prev_action.shape[-1], prev_action)
    b = state.is_first.shape[0]
    done = jnp.asarray(done, bool)
    sel = lambda new, old: jnp.where(done.reshape((b,) + (1,) * (new.ndim - 1)), new, old)
    return jax.tree_util.tree_map(sel, fresh, state)


def _finite_rows(tree, b) -> jax.Array:
    ok = jnp.ones((b,), bool)
    for leaf in jax.tree_util.tree_leaves(tree):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            ok = ok & jnp.all(jnp.isfinite(leaf.reshape(b, -1)), axis=-1)
    return ok


def decide(fns: FilterFns, config: FilterConfig, params, state: FilterState, obs, a_task):
    """The whole decision (pure; jit it or use :func:`make_safety_filter`). -> (a_exec, state, info)."""
    b = state.is_first.shape[0]
    if config.fallback == "hold" and fns.discrete:
        raise ValueError("FilterConfig(fallback='hold') needs continuous actions (a discrete filter has no hold "
                         "action but HALT)")
    engaged_before = jnp.zeros((b,), bool) if state.engaged is None else state.engaged
    a_halt = None
    if not fns.discrete:
        a_halt = (jnp.zeros_like(state.prev_action) if fns.halt_action is None
                  else fns.halt_action(state.prev_action)).astype(jnp.float32)
    latent = fns.observe(params, state.latent, state.prev_action, obs, state.is_first)
    z = fns.feat(latent)
    a_task_vec = fns.action_vec(a_task)
    q_task = fns.q(params, z, a_task)
    a_safe = a_halt if config.fallback == "hold" else fns.safe_action(params, z)
    if not fns.discrete and fns.fallback_dims is not None:   # pi_safe's dims + the task action's others
        a_safe = jnp.concatenate([a_safe[:, :fns.fallback_dims], a_task[:, fns.fallback_dims:]], -1)
    a_safe_vec = fns.action_vec(a_safe)
    # one uncertainty pass over [task; fallback] (one ensemble call instead of two)
    u_both = fns.uncertainty(params, jnp.concatenate([z, z], 0),
                             jnp.concatenate([a_task_vec.astype(jnp.float32), a_safe_vec.astype(jnp.float32)], 0))
    u_task, u_safe = u_both[:b], u_both[b:]
    v = fns.q(params, z, a_safe)
    valid = (_finite_rows(obs, b) & _finite_rows(a_task_vec, b) & _finite_rows(z, b) & jnp.isfinite(q_task)
             & jnp.isfinite(u_task) & jnp.isfinite(u_safe) & jnp.isfinite(v))
    latched = state.halted if config.latch_halt else jnp.zeros_like(state.halted)
    stuck = engaged_before if config.latch_fallback else jnp.zeros_like(engaged_before)
    allow = valid & ~latched & ~stuck & (q_task > config.delta) & (u_task <= config.epsilon)
    fallback = valid & ~latched & ~allow & (u_safe <= config.epsilon)
    halt = ~allow & ~fallback
    if config.on_halt == "fallback":      # the authors' filter: no HALT branch, a valid HALT step falls back
        fallback = fallback | (halt & valid & ~latched)
    if fns.discrete:
        a_exec = jnp.where(allow, a_task, jnp.where(fallback, a_safe, HALT_ACTION)).astype(jnp.int32)
        halt_vec = jnp.zeros_like(a_task_vec, jnp.float32)
    else:
        sel = lambda m: m[:, None]
        a_exec = jnp.where(sel(allow), a_task, jnp.where(sel(fallback), a_safe, a_halt)).astype(jnp.float32)
        halt_vec = fns.action_vec(a_halt)
    stop = halt & ~fallback                # a HALT that executes the halt action
    exec_vec = jnp.where(stop[:, None], halt_vec, jnp.where(allow[:, None], a_task_vec, a_safe_vec))
    keep = lambda new, old: jnp.where(valid.reshape((b,) + (1,) * (new.ndim - 1)), new, old)
    new_state = FilterState(latent=jax.tree_util.tree_map(keep, latent, state.latent),
                            prev_action=jnp.where(valid[:, None] | (stop[:, None] & ~fns.discrete), exec_vec,
                                                  state.prev_action).astype(jnp.float32),
                            is_first=state.is_first & ~valid,
                            halted=state.halted | (halt & config.latch_halt),
                            engaged=engaged_before | (valid & ~allow & ~state.is_first))
    clean = lambda x: jnp.where(jnp.isfinite(x), x, -jnp.inf)
    info = {"allowed": allow, "intervened": fallback & ~halt, "halted": halt, "invalid": ~valid,
            "q_task": clean(q_task), "u_task": clean(u_task), "u_safe": clean(u_safe), "value": clean(v),
            "safe_action": a_safe}
    return a_exec, new_state, info


def check_obs(obs_spec: Mapping[str, tuple], obs, batch: tuple[int, ...], who: str) -> None:
    """Raise ``ValueError`` naming the problem unless ``obs`` has exactly the spec's keys, each of shape
    ``batch + shape`` and the spec's dtype (``obs_spec``: {key: (per-sample shape, dtype)})."""
    if not isinstance(obs, Mapping) or set(obs) != set(obs_spec):
        got = sorted(obs) if isinstance(obs, Mapping) else type(obs).__name__
        raise ValueError(f"{who}: observation keys {got} != expected {sorted(obs_spec)}")
    for k, (shape, dtype) in obs_spec.items():
        x = obs[k]
        if tuple(x.shape) != tuple(batch) + tuple(shape):
            raise ValueError(f"{who}: obs[{k!r}] has shape {tuple(x.shape)}, expected {tuple(batch) + tuple(shape)}")
        if jnp.dtype(x.dtype) != jnp.dtype(dtype):
            raise ValueError(f"{who}: obs[{k!r}] has dtype {x.dtype}, expected {jnp.dtype(dtype)}")


def make_safety_filter(fns: FilterFns, config: FilterConfig, obs_spec: Mapping[str, tuple] | None = None):
    """Jitted ``safety_filter(params, filter_state, obs, a_task) -> (a_exec, new_state, info)``.

    obs_spec: optional {key: (per-sample shape, dtype)}; inputs are checked against it (and the
    batch size against ``filter_state``) before the jitted call, with errors naming the problem.
    """
    jitted = jax.jit(lambda p, s, o, a: decide(fns, config, p, s, o, a))

    def safety_filter(params, filter_state: FilterState, obs, a_task):
        b = filter_state.is_first.shape[0]
        if obs_spec is not None:
            check_obs(obs_spec, obs, (b,), "safety_filter")
        a = jnp.asarray(a_task)
        if fns.discrete:
            if a.shape != (b,) or not jnp.issubdtype(a.dtype, jnp.integer):
                raise ValueError(f"safety_filter: discrete a_task must be int (B={b},), got {a.dtype} {a.shape}")
            idx, hi = (None if isinstance(a, jax.core.Tracer) else np.asarray(a)), fns.num_actions
            bad = np.zeros(0, int) if idx is None else np.flatnonzero((idx < 0) | (idx >= hi if hi is not None else False))
            if bad.size:  # host values only: a traced call (jit / vmap by the caller) cannot be checked
                raise ValueError(f"safety_filter: discrete a_task out of range [0, {hi if hi is not None else '…'}): "
                                 f"{idx[bad][:5].tolist()} at rows {bad[:5].tolist()}")
        elif a.ndim != 2 or a.shape[0] != b:
            raise ValueError(f"safety_filter: continuous a_task must be (B={b}, A), got {a.shape}")
        return jitted(params, filter_state, obs, a)

    return safety_filter


def world_model_fns(wm_config, u_apply: Callable, solver: str, solver_config, num_actions: int | None = None,
                    discrete_actions=None, env=None, halt_hold_dims: tuple[int, ...] = ()) -> FilterFns:
    """Components from the RSSM (posterior mean, deterministic), an uncertainty function
    ``u_apply(u_params, z, a)`` and a trained solver. ``params = {"wm", "u", "q"}`` where ``q`` is
    the DDQN params or ``{"actor", "critic"}`` for SAC. discrete_actions (nA, A): DDQN action vectors.
    halt_hold_dims (SAC): action dimensions a HALT holds at their last command (block task: (6,)).
    """
    from unisafe_jax.reachability import ddqn, sac
    from unisafe_jax.world_model import get_feat, obs_step

    def observe(params, latent, prev_a, obs, is_first):
        post, _ = obs_step(params["wm"], wm_config, latent, prev_a, obs, is_first, jax.random.PRNGKey(0), sample=False)
        return post

    u = lambda params, z, a: u_apply(params["u"], z, a)
    if solver == "ddqn":
        acts = jnp.asarray(discrete_actions, jnp.float32)
        na = int(acts.shape[0])
        qf = lambda params, z, a: jnp.take_along_axis(ddqn.q_values(params["q"], solver_config, na, z),
                                                      a[:, None].astype(jnp.int32), -1)[:, 0]
        sa = lambda params, z: ddqn.safe_action(params["q"], solver_config, na, z)
        def action_vec(a):   # an index outside [0, nA) (e.g. HALT_ACTION, NaN scores) -> NaN: invalid input
            ok = ((a >= 0) & (a < na))[..., None]
            return jnp.where(ok, acts[jnp.clip(a, 0, na - 1)], jnp.nan)
        return FilterFns(observe, get_feat, qf, sa, u, action_vec, True, num_actions=na)
    if solver == "sac":
        if getattr(solver_config, "target", "safety") != "safety":
            raise ValueError(f"a safety filter needs a safety value; this SAC was trained on the "
                             f"{solver_config.target!r} target (a task policy's critic)")
        n = int(env.action_dim)          # the solver's action dimensions (<= the world model's)
        if n > int(wm_config.action_dim):
            raise ValueError(f"the SAC solver acts on {n} dimensions, the world model's actions have "
                             f"{wm_config.action_dim}")
        qf = lambda params, z, a: sac.q_value(params["q"]["critic"], solver_config, z, a[:, :n])
        sa = lambda params, z: sac.safe_action(params["q"]["actor"], solver_config, env, z)
        return FilterFns(observe, get_feat, qf, sa, u, lambda a: a.astype(jnp.float32), False,
                         halt_action=hold_dims_halt(halt_hold_dims),
                         fallback_dims=n if n < int(wm_config.action_dim) else None)
    raise ValueError(f"unknown solver {solver!r}; choose 'ddqn' or 'sac'")


__all__ = ["HALT_ACTION", "ON_HALT", "FALLBACKS", "FilterFns", "FilterConfig", "FilterState", "init_filter_state", "reset_filter_state", "decide", "check_obs",
           "make_safety_filter", "world_model_fns", "hold_dims_halt"]


@dataclasses.dataclass(frozen=True)
class SafetyFilter:
    """A runtime safety filter built from the stage results (world model, uncertainty, value).

    ``filter = SafetyFilter.from_parts(world_model, uncertainty, value)``; then per step
    ``a_exec, state, info = filter(state, obs, a_task)`` from ``state = filter.init(batch)``. One jitted
    decision (:func:`decide`), compiled once per batch size; ``obs`` is checked against the world
    model's observation spec (keys, shapes, dtypes) before the call."""

    fns: FilterFns
    config: FilterConfig
    params: Any
    obs_spec: Mapping[str, tuple]
    action_dim: int
    world_model_config: Any
    manifest: Mapping | None = None      # filter.json of a saved filter (unisafe_jax.saved_filter); None in memory

    @classmethod
    def from_parts(cls, world_model, uncertainty, value, config: FilterConfig | None = None,
                   halt_hold_dims: tuple[int, ...] = ()) -> "SafetyFilter":
        """``config`` defaults to ``FilterConfig(delta=max(value.delta, 0.05), epsilon=uncertainty's
        epsilon_hat)``; an ``uncertainty`` of None (LatentSafe, CQL) never flags a transition as OOD."""
        import numpy as np

        wm_config = world_model.config
        if uncertainty is None:
            u_apply, u_params, eps = (lambda p, z, a: jnp.zeros(z.shape[:1], z.dtype)), {}, float("inf")
        else:
            u_apply, u_params, eps = uncertainty.pure, uncertainty.params, uncertainty.epsilon_hat
            if eps is None:
                raise ValueError("the uncertainty is not calibrated (epsilon_hat is None)")
        if config is None:
            config = FilterConfig(delta=max(float(value.delta), 0.05), epsilon=float(eps) if np.isfinite(eps) else 1e30)
        if value.discrete and config.fallback == "hold":
            raise ValueError("FilterConfig(fallback='hold') needs continuous actions: a discrete (DDQN) filter "
                             "has no hold action but HALT")
        if value.discrete:
            fns = world_model_fns(wm_config, u_apply, "ddqn", value.solver_config,
                                  discrete_actions=jnp.eye(wm_config.action_dim))
        else:
            from unisafe_jax.reachability.api import _ActionSpace
            fns = world_model_fns(wm_config, u_apply, "sac", value.solver_config, env=_ActionSpace(value.action_dim),
                                  halt_hold_dims=halt_hold_dims)
        spec = {k: (tuple(shape), dtype) for k, shape, dtype in wm_config.obs_spec}
        params = {"wm": world_model.params, "u": u_params, "q": value.params}
        return cls(fns=fns, config=config, params=params, obs_spec=spec, action_dim=int(wm_config.action_dim),
                   world_model_config=wm_config)

    @property
    def _call(self):
        f = self.__dict__.get("_jitted")
        if f is None:
            f = make_safety_filter(self.fns, self.config, self.obs_spec)
            object.__setattr__(self, "_jitted", f)
        return f

    def init(self, batch: int, prev_action=None) -> FilterState:
        """A fresh filter state for ``batch`` rollouts (HALT cleared, next observation is_first)."""
        from unisafe_jax.world_model import initial_state

        return init_filter_state(initial_state(self.world_model_config, (batch,)), self.action_dim, prev_action)

    def __call__(self, state: FilterState, obs, a_task):
        """One decision for a batch: ``(state, obs {key: (B, ...)}, a_task (B, A) or (B,) indices)
        -> (a_exec, state, info)`` (see :func:`make_safety_filter`)."""
        import chex

        chex.assert_equal_shape_prefix([state.prev_action, a_task], 1)
        return self._call(self.params, state, obs, a_task)


__all__ += ["SafetyFilter"]


def _flatten_filter(f: SafetyFilter):
    static = (f.fns, f.config, tuple(f.obs_spec.items()), f.action_dim, f.world_model_config,
              None if f.manifest is None else json.dumps(f.manifest, sort_keys=True))
    return (f.params,), static


def _unflatten_filter(static, children):
    fns, config, spec, action_dim, wm_config, man = static
    return SafetyFilter(fns=fns, config=config, params=children[0], obs_spec=dict(spec), action_dim=action_dim,
                        world_model_config=wm_config, manifest=None if man is None else json.loads(man))


# a pytree: params are the leaves, everything else static (a SafetyFilter can be a jit argument)
jax.tree_util.register_pytree_node(SafetyFilter, _flatten_filter, _unflatten_filter)

# saving and loading: unisafe_jax.saved_filter (manifest v2), re-exported here lazily (PEP 562), since
# saved_filter builds on this module: no import cycle either way round.
def __getattr__(name):
    if name in ("save_filter", "load_filter"):
        from unisafe_jax import saved_filter

        return getattr(saved_filter, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ += ["save_filter", "load_filter"]
