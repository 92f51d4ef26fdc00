"""Which kind of latent each stage sees -- the one place this is decided (issue 30, DESIGN §6).

The OOD threshold eps_hat is a (1 - alpha_trans) quantile of the uncertainty ``u = D(z, a)`` on ID
calibration transitions, so it only means "at most alpha_trans of an ID trajectory's transitions
score above it" for the kind of latent ``z`` it was calibrated on. The safety value is a discounted
minimum over time, so one exceedance in an imagined rollout makes a state unsafe: every stage that
scores ``u`` or learns from it must see the same kind of latent, or the imagined exceedance rate
must be shown (``python -m experiments.exceedance_rates``) to stay within 2 alpha_trans.

Stage                                     latent                         where
----------------------------------------  -----------------------------  -------------------------------------------
ensemble training (input normalisation)   posterior MEANS                ``UncertaintyConfig.sample_posterior=False``
eps_hat calibration, ID FPR               posterior MEANS                ``uncertainty.api.fit`` (always means)
imagination (value training, critic in)   prior, :data:`IMAGINATION_SAMPLE` ``ReachabilityConfig.sample`` (None: this)
imagination start pools                   posterior MEANS                ``pool_from_encoded`` / ``rendered_start_pool``
runtime filter                            posterior MEANS                ``filter.world_model_fns`` (``sample=False``)

``IMAGINATION_SAMPLE``: see the value below and its comment for the measurement that chose it.
"""

from __future__ import annotations

# Imagination on prior means (False) or prior samples (True). Placeholder: decided by measurement.
IMAGINATION_SAMPLE = True

__all__ = ["IMAGINATION_SAMPLE"]
