"""Drop a saved safety filter around someone else's environment and policy.

* :class:`BraxSafetyFilter` (:mod:`unisafe_jax.wrappers.brax`): a ``brax.envs.Wrapper`` that filters
  the action inside the jitted ``step`` (``jax.vmap`` / ``jit`` / brax's training wrappers).
* :class:`GymSafetyFilter` (:mod:`unisafe_jax.wrappers.gym`): a ``gymnasium.Wrapper`` for host-side
  environments (numpy in, numpy out; ``pip install unisafe-jax[gym]``), and
  :class:`GymVectorSafetyFilter` for gymnasium vector envs (one batched filter call per step).

Both report the same ``info`` names (``wrappers._actions.INFO_NAMES``) and ``info["cost"]`` = 1.0
where the filter overrode the task action (fallback or HALT).
"""

from unisafe_jax.wrappers.brax import BraxSafetyFilter

__all__ = ["BraxSafetyFilter", "GymSafetyFilter", "GymVectorSafetyFilter"]


def __getattr__(name):
    if name in ("GymSafetyFilter", "GymVectorSafetyFilter"):   # gymnasium is an optional extra: imported on use
        from unisafe_jax.wrappers import gym

        return getattr(gym, name)
    raise AttributeError(name)
