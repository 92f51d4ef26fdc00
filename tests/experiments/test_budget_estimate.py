"""experiments._budget.estimate's evaluation row, counted against a hand count of the frames an
experiment renders and encodes (the rate probes replaced by fixed rates, so the count is exact)."""

import pytest

from experiments import _budget
from experiments._dubins_pipeline import SIZES

FRAME_S = 1e-3


@pytest.fixture
def fixed_rates(monkeypatch):
    rate = {"steps": 10, "compile_s": 0.0, "step_s": 0.0, "seconds": 0.0}
    monkeypatch.setattr(_budget, "world_model_rate", lambda sizes, seeds: dict(rate))
    monkeypatch.setattr(_budget, "ensemble_rate", lambda sizes: dict(rate))
    monkeypatch.setattr(_budget, "ddqn_rate", lambda sizes, seeds: dict(rate))
    monkeypatch.setattr(_budget, "frame_rate", lambda sizes, failure: {"compile_s": 0.0, "frame_s": FRAME_S})
    monkeypatch.setattr(_budget, "data_rate", lambda sizes, setting, gt: {"compile_s": 0.0, "trajectory_s": 0.0})


@pytest.mark.parametrize("seeds", [1, 3])
def test_the_grid_is_encoded_once_per_world_model_not_per_value(fixed_rates, seeds):
    """dubins_obstacle evaluates LatentSafe and UNISafe on each seed's world model with the grid's
    latents shared (evaluate(shared=)): 2 frames per grid state once per seed, the closed loops per
    value (2 + steps frames per rollout), the DDQN start pools, the uncertainty stage's dataset encoding."""
    s = SIZES["quick"]
    est = _budget.estimate(s, seeds, variants=2, setting="obstacle", gt=object())
    grid = s.eval_xy ** 2 * s.eval_theta
    loops = (s.rollouts_total + s.rollouts_challenging) * (2 + s.rollout_steps)
    pools = 2 * s.render_starts * 2 * (seeds if seeds > 1 else 1)
    uq = seeds * _budget.dataset_trajectories(s, "obstacle") * _budget.MAX_LEN
    frames = seeds * 2 * grid + seeds * 2 * loops + pools + uq
    assert est["rows"]["evaluation"]["seconds"] == pytest.approx(frames * FRAME_S)


def test_separately_trained_world_models_each_encode_the_grid(fixed_rates):
    """dubins_ablation: one world model per (random count, seed), monitor only (no closed loops)."""
    s = SIZES["quick"]
    datasets = [_budget.dataset_trajectories(s, "obstacle", n) for n in (0, 10) for _ in range(2)]
    est = _budget.estimate(s, 2, variants=4, methods=2, vmapped=False, world_models=4, rollouts=False,
                           setting="obstacle", gt=object(), datasets=datasets)
    grid = s.eval_xy ** 2 * s.eval_theta
    pools = 2 * s.render_starts * 4 * 2
    uq = 2 * 2 * int(sum(datasets) / len(datasets)) * _budget.MAX_LEN
    assert est["rows"]["evaluation"]["seconds"] == pytest.approx((4 * 2 * grid + pools + uq) * FRAME_S)
