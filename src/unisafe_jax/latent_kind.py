"""Which kind of latent each stage sees -- the one place this is decided (issue 30, DESIGN §6).

The OOD threshold eps_hat is a (1 - alpha_trans) quantile of the uncertainty ``u = D(z, a)`` on ID
calibration transitions, so it only means "at most alpha_trans of an ID trajectory's transitions
score above it" for the kind of latent ``z`` it was calibrated on. The safety value is a discounted
minimum over time, so one exceedance in an imagined rollout makes a state unsafe: every stage that
scores ``u`` or learns from it must see the same kind of latent, or the imagined exceedance rate
must be shown (``python -m experiments.exceedance_rates``) to stay within 2 alpha_trans.

**The choice: means everywhere.** Every stage sees the mean of its distribution over latents:

==========================================  ==============================  ==============================================
stage                                       latent                          where
==========================================  ==============================  ==============================================
ensemble training (its input normalisation) posterior means                 ``UncertaintyConfig.sample_posterior=False``
eps_hat calibration, ID false-positive rate posterior means                 ``uncertainty.api.fit`` (always means)
imagination start pools                     posterior means                 ``pool_from_encoded`` / ``rendered_start_pool``
imagination (u, l_z, the critic's inputs)   prior means (:data:`IMAGINATION_SAMPLE`)  ``ReachabilityConfig.sample`` (None: this)
LOMPO's imagination (reward head, penalty)  prior means (:data:`IMAGINATION_SAMPLE`)  ``offline_rl.lompo`` ``sample`` (None: this)
runtime filter                              posterior means                 ``filter.world_model_fns`` (``sample=False``)
==========================================  ==============================  ==============================================

Imagination can only be the prior, so "one kind" means the prior's mean where the data stages use
the posterior's mean: deterministic latents of the same construction (``stoch`` = the Gaussian's
mean, or the categorical's mode) that the ensemble was trained on, eps_hat calibrated on, and the
filter queries the critic on. Prior *samples* (the old default, ``sample=True``) add the prior's
noise (``min_std`` 0.1 per stochastic dimension) to every imagined step: inputs the ensemble never
saw, scored against a threshold calibrated without that noise.

The measurement (``experiments.exceedance_rates``, quick presets, 2026-12-18, 2-core CPU): on the
block task's quick model (log |JRD|, eps_hat 2.39, held-out ID trajectories, 30 imagined steps from
step 5) 2.0 % of posterior transitions exceed eps_hat, 2.7 % of imagined ones with prior samples
(20 % of the windows cross at least once) and 0.0 % with prior means (no window crosses): means stay
within 2 alpha_trans, samples reach it. On the Dubins OOD-only quick model (pairwise C-S, eps_hat
5.04, its 50 calibration trajectories, 20 steps): posterior means 0.4 %, imagined prior means 11.4 %
(14.6 % at step 10, 21.4 % at step 19; 26 % of windows cross), prior samples 19.1 % (18.8 %, 31.0 %;
52 % cross). Means are closer to the calibration kind there too, but neither stays within
2 alpha_trans past ~5 steps -- that part is
the world model's drift (issue 29), which a latent kind cannot fix; the terminal horizon and gamma
(:mod:`unisafe_jax.reachability.env`, :mod:`unisafe_jax.reachability.sac`) bound how much of it the
value remembers. ``sample=True`` stays available as an option (``ReachabilityConfig(sample=True)``).

**A threshold on the value's own kind (opt-in, not the paper's):**
:mod:`unisafe_jax.uncertainty.imagined_calibration` calibrates a second threshold on imagined ID
rollouts (prior means) -- what the value scores -- so its imagined exceedance rate is alpha_trans by
construction; the runtime filter keeps eps_hat (``dubins_obstacle`` / ``dubins_ood_only --value-epsilon
imagined``). On the
quick Dubins obstacle model trained on 1050 trajectories it removes UNISafe's over-conservatism and,
with it, the FPR gain over LatentSafe (RESULTS.md, issue 30).

**Each kind its own threshold (opt-in, not the paper's):** an imagined rollout's first transition
leaves a start of the pool -- a posterior mean, the kind eps_hat was calibrated on and the runtime
filter scores -- so ``ReachabilityConfig.start_epsilon`` / ``latent_env(start_epsilon=)`` judges it
against eps_hat while the imagined transitions meet the imagination-calibrated threshold
(``--value-epsilon per_kind``). On the quick Dubins OOD-only model trained on 1000 trajectories it
lifts the paper's monitor max_a Q from B.Acc 0.675 (eps_hat throughout) / 0.733 (the imagined
threshold throughout) to 0.813 (3 seeds); on the quick obstacle task it removes most of UNISafe's
gain, as the imagined threshold does (RESULTS.md, issue 30).
"""

from __future__ import annotations

# Imagination on prior means (False) or prior samples (True): means (the module docstring says why).
IMAGINATION_SAMPLE = False

__all__ = ["IMAGINATION_SAMPLE"]
