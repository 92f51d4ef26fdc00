"""Drop a saved safety filter around someone else's environment and policy.

* :class:`BraxSafetyFilter` (:mod:`unisafe_jax.wrappers.brax`): a ``brax.envs.Wrapper`` that filters
  the action inside the jitted ``step`` (``jax.vmap`` / ``jit`` / brax's training wrappers).
* :class:`GymSafetyFilter` (:mod:`unisafe_jax.wrappers.gym`): a ``gymnasium.Wrapper`` for host-side
  environments (numpy in, numpy out; ``pip install unisafe-jax[gym]``).
"""

from unisafe_jax.wrappers.brax import BraxSafetyFilter

__all__ = ["BraxSafetyFilter", "GymSafetyFilter"]


def __getattr__(name):
    if name == "GymSafetyFilter":   # gymnasium is an optional extra: imported on first use
        from unisafe_jax.wrappers.gym import GymSafetyFilter

        return GymSafetyFilter
    raise AttributeError(name)
