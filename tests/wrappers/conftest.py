import dataclasses

from unisafe_jax.filter import SafetyFilter


def make_filter(parts, delta=None, epsilon=None) -> SafetyFilter:
    """The parts' filter; ``delta`` / ``epsilon`` override the thresholds (to force a branch)."""
    wm, u, value = parts
    flt = SafetyFilter.from_parts(wm, u, value)
    over = {k: v for k, v in (("delta", delta), ("epsilon", epsilon)) if v is not None}
    return SafetyFilter.from_parts(wm, u, value, config=dataclasses.replace(flt.config, **over)) if over else flt
