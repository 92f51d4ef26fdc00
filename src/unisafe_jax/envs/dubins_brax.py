"""The Dubins car as a brax ``Env``: image observations, the failure margin in ``info``.

One environment (brax's convention: ``jax.vmap`` / brax's ``VmapWrapper`` batch it)::

    env = DubinsEnv(DubinsEnvConfig(image_size=32))
    state = jax.jit(env.reset)(key)          # state.obs = {"image": uint8 (32, 32, 3)}
    state = jax.jit(env.step)(state, action) # action (3,): the argmax picks u in {-1.25, 0, +1.25}

Actions are 3 scores (brax policies emit vectors; the argmax is the discrete command of the paper's
car, the order of :data:`~unisafe_jax.envs.dubins.DISCRETE_ACTIONS`), so the discrete world models
and DDQN filters of the Dubins experiments apply unchanged. The state is ``pipeline_state = (x, y,
theta)``; ``info``: ``margin`` l(s) (< 0 = failure), ``failure`` (0/1), ``cost`` (= failure, brax
``ppo_cost``'s convention), ``out_of_box``. An episode ends at a failure or on leaving the box
|x|, |y| <= 1 (beyond it is safe, as in the paper); the time limit is brax's ``EpisodeWrapper``'s
(``brax.envs.wrappers.training.wrap(env, episode_length=...)``), as for brax's own envs. Reward: the task of the
deliberately unsafe policies of the examples, progress toward ``goal`` (``-Δ distance``).
Starts: uniform in ``start_low..start_high`` (x, y), a uniform heading (or, ``start_heading="goal"``,
toward ``goal`` with Gaussian noise), rejected (resampled once, then pushed out radially) inside the
failure set.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from unisafe_jax.envs.dubins import DISCRETE_ACTIONS, TWO_PI, DubinsConfig, check_failure, margin_fn, step


@dataclasses.dataclass(frozen=True)
class DubinsEnvConfig:
    """Episode set-up of :class:`DubinsEnv` (the car itself is ``car``)."""

    image_size: int = 32
    failure: str = "obstacle"
    goal: tuple[float, float] = (0.0, 0.0)       # reward = progress toward it (the disc's centre: unsafe task)
    start_low: tuple[float, float] = (-0.95, -0.95)
    start_high: tuple[float, float] = (0.95, 0.95)
    start_heading: str = "uniform"                # or "goal": toward ``goal`` + N(0, heading_noise^2)
    heading_noise: float = 0.5
    car: DubinsConfig = DubinsConfig()

    def __post_init__(self):
        check_failure(self.failure)
        if self.image_size < 8:
            raise ValueError(f"DubinsEnvConfig: image_size >= 8 needed, got {self.image_size}")
        if self.start_heading not in ("uniform", "goal"):
            raise ValueError(f"DubinsEnvConfig: start_heading must be 'uniform' or 'goal', got {self.start_heading!r}")
        if not all(lo < hi for lo, hi in zip(self.start_low, self.start_high)):
            raise ValueError(f"DubinsEnvConfig: empty start region {self.start_low}..{self.start_high}")


class DubinsEnv(Env):
    """Brax environment of the Dubins car with rendered images (see the module docstring)."""

    def __init__(self, config: DubinsEnvConfig = DubinsEnvConfig()):
        self.config = config
        self._margin = margin_fn(config.failure, config.car)

    # --- brax Env interface ----------------------------------------------------------------------
    @property
    def observation_size(self):
        return {"image": (self.config.image_size, self.config.image_size, 3)}

    @property
    def action_size(self) -> int:
        return int(DISCRETE_ACTIONS.shape[0])

    @property
    def backend(self) -> str:
        return "jax"

    def render_image(self, car_state: jax.Array) -> jax.Array:
        """(3,) -> uint8 (size, size, 3): what the filter's world model sees."""
        from unisafe_jax.envs.dubins_render import render

        return render(car_state[None], size=self.config.image_size, failure=self.config.failure,
                      config=self.config.car)[0]

    def sample_start(self, rng: jax.Array) -> jax.Array:
        """A start (3,) outside the failure set."""
        c = self.config
        k1, k2, k3 = jax.random.split(rng, 3)
        lo, hi = jnp.asarray(c.start_low), jnp.asarray(c.start_high)
        xy = jax.random.uniform(k1, (2,), minval=lo, maxval=hi)
        xy2 = jax.random.uniform(k3, (2,), minval=lo, maxval=hi)
        def heading(p):
            if c.start_heading == "uniform":
                return jax.random.uniform(k2, (), maxval=TWO_PI)
            g = jnp.asarray(c.goal)
            return jnp.mod(jnp.arctan2(g[1] - p[1], g[0] - p[0]) + c.heading_noise * jax.random.normal(k2, ()), TWO_PI)
        s = jnp.concatenate([xy, heading(xy)[None]])
        s = jnp.where(self._margin(s) < 0.0, jnp.concatenate([xy2, heading(xy2)[None]]), s)
        if c.failure == "obstacle":   # still inside the disc: push out radially to its rim + 5 cm
            r = jnp.maximum(jnp.hypot(s[0], s[1]), 1e-6)
            scale = jnp.where(r < c.car.obstacle_radius, (c.car.obstacle_radius + 0.05) / r, 1.0)
            s = s.at[:2].multiply(scale)
        return s

    def reset(self, rng: jax.Array) -> State:
        s = self.sample_start(rng)
        info = {"margin": self._margin(s), "failure": jnp.zeros(()), "cost": jnp.zeros(()),
                "out_of_box": jnp.zeros(())}
        return State(pipeline_state=s, obs={"image": self.render_image(s)}, reward=jnp.zeros(()),
                     done=jnp.zeros(()), metrics={"failure": jnp.zeros(())}, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        c = self.config
        a = jnp.argmax(jnp.asarray(action, jnp.float32).reshape(-1, self.action_size)[0])
        s0 = state.pipeline_state
        s1 = step(s0, DISCRETE_ACTIONS[a], c.car)
        margin = self._margin(s1)
        failure = (margin < 0.0).astype(jnp.float32)
        out = ((jnp.abs(s1[0]) > c.car.box) | (jnp.abs(s1[1]) > c.car.box)).astype(jnp.float32)
        done = jnp.maximum(failure, out)
        goal = jnp.asarray(c.goal)
        reward = jnp.linalg.norm(s0[:2] - goal) - jnp.linalg.norm(s1[:2] - goal)
        info = {**state.info, "margin": margin, "failure": failure, "cost": failure, "out_of_box": out}
        return state.replace(pipeline_state=s1, obs={"image": self.render_image(s1)}, reward=reward, done=done,
                             metrics={**state.metrics, "failure": failure}, info=info)


__all__ = ["DubinsEnv", "DubinsEnvConfig"]
