"""Jitted versions of the public functions, shared by all tests so each shape compiles once
(eager lax.scan re-traces and recompiles its body on every call)."""

import jax

import unisafe_jax.world_model as wm

observe = jax.jit(wm.observe, static_argnums=(1,), static_argnames=("sample",))
imagine = jax.jit(wm.imagine, static_argnums=(1,), static_argnames=("policy", "horizon", "sample"))
obs_step = jax.jit(wm.obs_step, static_argnums=(1,), static_argnames=("sample",))
img_step = jax.jit(wm.img_step, static_argnums=(1,), static_argnames=("sample",))
decode = jax.jit(wm.decode, static_argnums=(1,))
failure_margin = jax.jit(wm.failure_margin, static_argnums=(1,))
failure_logit = jax.jit(wm.failure_logit, static_argnums=(1,))
prior_ensemble = jax.jit(wm.prior_ensemble, static_argnums=(1,))
loss = jax.jit(wm.world_model_loss, static_argnums=(1,))
