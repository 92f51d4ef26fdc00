"""A task policy that acts on a world model's posterior, for the MJX closed loop.

:class:`LatentActorPolicy` keeps its own posterior of the world model (``obs_step`` on the current
observation, the previous *executed* action and ``is_first``) and returns ``actor(feat)``. The
previous action is read from the environment (``state.info["last_action"]``, what the block env
executed): under a safety filter the executed action may be the fallback, not the policy's own
proposal, and the posterior must follow what happened. A first step (sim time 0, or ``t == 0`` for
states without a simulator) restarts the posterior (``is_first``: previous state and action
zeroed), also after an auto-reset that left the old episode's ``last_action`` behind. Networks come in as the closed loop's
``policy_params = {"wm": world-model params, "actor": actor params}`` (traced, not folded into the
program). The filter keeps a posterior of its own (the same computation twice when both use the
same world model; kept separate so the policy is any policy to the filter).

    policy = LatentActorPolicy(world_model.config, task_policy.actor_fn())
    run = make_closed_loop(env, policy, fns, config, T, latent0=...)
    out = run(filter_params, keys, None, {"wm": world_model.params, "actor": task_policy.params["actor"]})
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp


def _is_first(state) -> jax.Array:
    """Whether ``state`` starts an episode: sim time 0 when the state has an MJX ``pipeline_state``
    (Brax's ``AutoResetWrapper`` swaps in a fresh one but leaves ``info`` alone -- the block env's own
    test), else ``info["t"] == 0``."""
    ps = getattr(state, "pipeline_state", None)
    if ps is not None and hasattr(ps, "time"):
        return jnp.asarray(ps.time) <= 0.0
    return jnp.asarray(state.info["t"]) == 0


@dataclasses.dataclass(frozen=True)
class LatentActorPolicy:
    """``init(key, state) -> carry``; ``act(carry, state, params) -> (carry, action (A,))`` on one env.

    wm_config: the world model's config; actor: pure ``(actor_params, feat (1, F)) -> (1, A)``;
    obs_keys: the observation keys the world model reads."""
    wm_config: Any
    actor: Callable
    obs_keys: tuple[str, ...] = ("front", "wrist", "ee_pose")

    def init(self, key, state):
        from unisafe_jax.world_model import initial_state

        del key, state
        return {"latent": initial_state(self.wm_config, (1,))}

    def act(self, carry, state, params):
        from unisafe_jax.world_model import get_feat, obs_step

        obs = {k: state.obs[k][None] for k in self.obs_keys}
        prev = jnp.asarray(state.info["last_action"], jnp.float32)[None]
        first = _is_first(state)[None]
        post, _ = obs_step(params["wm"], self.wm_config, carry["latent"], prev, obs, first, jax.random.PRNGKey(0),
                           sample=False)
        action = self.actor(params["actor"], get_feat(post))[0]
        return {"latent": post}, action


__all__ = ["LatentActorPolicy"]
