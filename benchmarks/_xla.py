"""Small helpers shared by the benchmarks."""

from __future__ import annotations


def xla_flops(fn, *args) -> float:
    """XLA's cost-analysis FLOP count of one call of the jitted ``fn`` (nan where the backend
    gives none). Note: XLA counts a while-loop (``lax.scan``) body once, not once per iteration."""
    try:
        cost = fn.lower(*args).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        return float(cost.get("flops", float("nan")))
    except Exception:   # noqa: BLE001 - cost analysis is optional and backend-dependent
        return float("nan")
