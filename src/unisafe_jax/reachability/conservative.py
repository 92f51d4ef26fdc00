"""Conservative baselines (paper appendix "Is model-based imagination or explicit UQ essential?").

Penalty (paper eq. bc-loss, Kumar et al. 2020)::

    alpha * E_{z ~ D} [ log sum_a exp Q(z, a) - E_{a ~ pi_beta(.|z)} Q(z, a) ]

* **CQL** (``conservative="cql"``): Bellman updates AND the penalty on *dataset* latent
  transitions only (no imagination); pass ``dataset=`` (a :class:`~env.Transition` set) to
  ``ddqn_train`` / ``sac_train``.
* **COMBO** (``conservative="combo"``, Yu et al. 2021): the Bellman batch mixes real offline
  transitions (a fraction ``combo_real_ratio``, default 0.5) with imagined ones, and the penalty
  pushes Q **down** on model-generated state-actions and **up** on dataset state-actions::

      alpha * ( E_{z ~ imagined} [ log sum_a exp Q(z, a) ] - E_{(z, a) ~ D} [ Q(z, a) ] )

  (:func:`combo_penalty_discrete`, :func:`combo_penalty_continuous`). No uncertainty is used. The
  paper's appendix reads as applying the CQL penalty to imagined transitions with the imagined
  action as the "data" action; with the solver's own epsilon-greedy actions in the replay, that
  pushes Q *up* on the solver's choices -- the opposite of COMBO's conservatism -- so we follow
  the COMBO paper.

Both bias the value, so its zero level set no longer separates safe from unsafe: a threshold
``delta`` is chosen on calibration data with :func:`select_value_threshold`.
For continuous actions ``log sum_a exp Q`` becomes ``log int exp Q(z, a) da`` over [-1, 1]^A,
estimated from ``N`` uniform actions: ``logsumexp_i Q(z, a_i) - log N + A log 2``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


def cql_penalty_discrete(q_all: jax.Array, action: jax.Array) -> jax.Array:
    """mean_B [logsumexp_a Q(z, a) - Q(z, a_data)]; q_all (B, nA), action (B,) int -> ()."""
    q_data = jnp.take_along_axis(q_all, action[:, None].astype(jnp.int32), axis=-1)[:, 0]
    return jnp.mean(jax.nn.logsumexp(q_all, axis=-1) - q_data)


def cql_penalty_continuous(q_uniform: jax.Array, q_data: jax.Array, action_dim: int) -> jax.Array:
    """mean_B [log int exp Q da - Q(z, a_data)] with q_uniform (N, B) at N uniform actions in [-1,1]^A."""
    n = q_uniform.shape[0]
    lse = jax.nn.logsumexp(q_uniform, axis=0) - jnp.log(n) + action_dim * jnp.log(2.0)
    return jnp.mean(lse - q_data)


def combo_penalty_discrete(q_model_all: jax.Array, q_data: jax.Array) -> jax.Array:
    """mean [logsumexp_a Q(z_model, a)] - mean [Q(z_data, a_data)]; (Bm, nA), (Bd,) -> ()."""
    return jnp.mean(jax.nn.logsumexp(q_model_all, axis=-1)) - jnp.mean(q_data)


def combo_penalty_continuous(q_model_uniform: jax.Array, q_data: jax.Array, action_dim: int) -> jax.Array:
    """mean [log int exp Q(z_model, a) da] - mean [Q(z_data, a_data)], with q_model_uniform (N, Bm)
    at N uniform actions in [-1, 1]^A (same estimator as :func:`cql_penalty_continuous`)."""
    n = q_model_uniform.shape[0]
    lse = jax.nn.logsumexp(q_model_uniform, axis=0) - jnp.log(n) + action_dim * jnp.log(2.0)
    return jnp.mean(lse) - jnp.mean(q_data)


def split_batch(batch_size: int, real_ratio: float) -> tuple[int, int]:
    """(real, imagined) sizes of a COMBO batch; each at least 1."""
    if not 0.0 < real_ratio < 1.0:
        raise ValueError(f"combo_real_ratio must be in (0, 1), got {real_ratio}")
    if batch_size < 2:
        raise ValueError(f"a COMBO batch needs batch_size >= 2, got {batch_size}")
    real = min(batch_size - 1, max(1, int(round(real_ratio * batch_size))))
    return real, batch_size - real


CONSERVATIVE = ("none", "cql", "combo")


def select_value_threshold(values, safe) -> tuple[float, float]:
    """delta maximising balanced accuracy of ``values > delta`` against boolean ``safe`` labels.

    Candidates are midpoints between consecutive sorted values (plus both ends). Returns
    (delta, balanced accuracy). Needs at least one safe and one unsafe example.
    """
    v = np.asarray(values, np.float64).ravel()
    s = np.asarray(safe, bool).ravel()
    if v.shape != s.shape:
        raise ValueError(f"values {v.shape} and safe {s.shape} differ")
    if not np.isfinite(v).all():
        raise ValueError("select_value_threshold: values contain NaN or inf")
    n_pos, n_neg = int(s.sum()), int((~s).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"select_value_threshold needs both classes (safe {n_pos}, unsafe {n_neg})")
    order = np.argsort(v, kind="stable")
    v, s = v[order], s[order]
    # threshold just below v[i] classifies v[i:] as safe; i = 0..n
    pos_above = n_pos - np.concatenate([[0], np.cumsum(s)])        # safe with index >= i
    neg_below = np.concatenate([[0], np.cumsum(~s)])               # unsafe with index < i
    bacc = 0.5 * (pos_above / n_pos + neg_below / n_neg)
    # only split where the value changes (ties cannot be separated)
    valid = np.ones(v.size + 1, bool)
    valid[1:-1] = v[1:] > v[:-1]
    bacc = np.where(valid, bacc, -1.0)
    i = int(np.argmax(bacc))
    if i == 0:
        delta = v[0] - 1.0
    elif i == v.size:
        delta = v[-1]
    else:
        delta = 0.5 * (v[i - 1] + v[i])
    return float(delta), float(bacc[i])


@dataclasses.dataclass(frozen=True)
class Variant:
    """What a reachability variant uses. ``margin = min(l_z if use_lz, kappa (eps - u) if use_ood)``."""
    name: str
    use_lz: bool
    use_ood: bool
    imagination: bool       # False: train on dataset transitions only
    conservative: bool      # add the CQL / COMBO penalty and pick delta on calibration data
    note: str = ""

    @property
    def conservative_mode(self) -> str:
        """The solver's ``conservative`` setting: none | cql | combo."""
        if not self.conservative:
            return "none"
        return "combo" if self.imagination else "cql"


VARIANTS = {
    "unisafe": Variant("unisafe", True, True, True, False, "l~ = min(l_z, kappa (eps - u))"),
    "latentsafe": Variant("latentsafe", True, False, True, False, "l_z only (Nakamura et al. 2025)"),
    "safeonly": Variant("safeonly", False, True, True, False,
                        "world model + ensemble trained on success-only data; every failure is OOD: "
                        "margin = kappa (eps - u)"),
    "cql": Variant("cql", True, False, False, True, "dataset transitions + conservative penalty"),
    "combo": Variant("combo", True, False, True, True,
                     "imagined + real transitions; Q pushed down on imagined, up on dataset state-actions"),
}


def get_variant(name: str) -> Variant:
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; choose one of {sorted(VARIANTS)}")
    return VARIANTS[name]


__all__ = ["cql_penalty_discrete", "cql_penalty_continuous", "combo_penalty_discrete", "combo_penalty_continuous",
           "split_batch", "CONSERVATIVE", "select_value_threshold", "Variant", "VARIANTS",
           "get_variant"]
