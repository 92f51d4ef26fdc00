"""Dubins-specific inputs of the reachability stage: the authors' rendered start pool and box rule.

The authors start imagination from random states of the box rendered with one step of history
and encoded (``sample_random_state`` in their Dubins env), not from dataset posteriors: every
region of the box is a start, including the never-visited ones near and inside the disc, which
is where the OOD term has to act. The true state of each start rides along for the privileged
box rule (:func:`dubins_box`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from unisafe_jax.reachability.api import Privileged
from unisafe_jax.reachability.imagination import StartPool, pool_from_sequences


def rendered_start_pool(world_model, n: int, failure: str, key) -> StartPool:
    """N random in-box states s1 = f(s0, a) (uniform position and heading, random action), rendered
    as the two frames (s0, s1), encoded; the posterior means at s1 with ``priv = s1``."""
    from unisafe_jax.envs import dubins

    wm_config = world_model.config
    if len(wm_config.image_keys) != 1 or wm_config.vector_keys:
        raise ValueError("a rendered Dubins start pool needs a world model that reads exactly one image")
    if n < 1:
        raise ValueError(f"rendered_start_pool needs n >= 1, got {n}")
    cfg = dubins.DubinsConfig()
    k1, k2, k3, k4 = jax.random.split(key, 4)
    s0 = jnp.concatenate([jax.random.uniform(k1, (n, 2), minval=-cfg.box, maxval=cfg.box),
                          jax.random.uniform(k2, (n, 1), maxval=dubins.TWO_PI)], -1)
    a = jax.random.randint(k3, (n,), 0, len(dubins.DISCRETE_ACTIONS))
    s1 = dubins.step_discrete(s0, a, cfg)
    imgs = dubins.render(jnp.stack([s0, s1], 1), size=wm_config.image_size, failure=failure, config=cfg)
    act = jnp.stack([jax.nn.one_hot(a, wm_config.action_dim), jnp.zeros((n, wm_config.action_dim))], 1)
    return pool_from_sequences(world_model.params, wm_config, {wm_config.image_keys[0]: imgs}, act, k4, priv=s1,
                               sample=False)




def dubins_box(discrete: bool = True) -> Privileged:
    """The paper's Dubins rule: no OOD penalty outside |x|, |y| <= 1, and leaving the box is
    terminal with margin +1 (the authors' ``g_x = 1``, done)."""
    from unisafe_jax.envs import dubins

    step = (lambda s, a: dubins.step_discrete(s, a)) if discrete else (
        lambda s, a: dubins.step(s, a[..., 0] * dubins.DubinsConfig().u_max))
    return Privileged(step=step, mask=lambda s: dubins.in_box(s), terminal=lambda s: ~dubins.in_box(s))


__all__ = ["rendered_start_pool", "dubins_box"]
