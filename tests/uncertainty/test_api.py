"""``Uncertainty.score_all_actions``: every action for every latent, in fixed-size chunks."""

import jax
import numpy as np
import pytest

from unisafe_jax.uncertainty.api import Uncertainty
from unisafe_jax.uncertainty.ensemble import EnsembleConfig, init_ensemble
from unisafe_jax.uncertainty.interface import _jitted_all_actions

CFG = EnsembleConfig(num_members=3, d_in=6 + 2, d_out=5, hidden_mults=(2,))


def _uncertainty(method="pairwise_cs"):
    return Uncertainty(method=method, params=init_ensemble(CFG, jax.random.PRNGKey(0)), model_config=CFG)


@pytest.mark.parametrize("method", ["pairwise_cs", "jrd", "total"])
def test_chunked_scores_equal_one_transition_at_a_time(method):
    u = _uncertainty(method)
    rng = np.random.default_rng(1)
    feat = rng.normal(size=(23, 6)).astype(np.float32)
    actions = np.eye(2, dtype=np.float32)
    chunked = np.asarray(u.score_all_actions(feat, actions, batch=7))       # 4 chunks, the last padded
    whole = np.asarray(u.score_all_actions(feat, actions, batch=None))
    # the reference: the single-action scorer, one action column at a time
    ref = np.stack([np.asarray(u.score(feat, np.repeat(actions[i:i + 1], 23, 0))) for i in range(2)], -1)
    assert chunked.shape == whole.shape == (23, 2)
    np.testing.assert_allclose(chunked, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(whole, ref, rtol=1e-5, atol=1e-5)


def test_every_chunk_shares_one_compilation():
    u = _uncertainty()
    fn = _jitted_all_actions(u.method, u.model_config)
    fn.clear_cache()
    rng = np.random.default_rng(2)
    for n in (9, 23, 30):     # different B, same chunk shape (5, 6)
        u.score_all_actions(rng.normal(size=(n, 6)).astype(np.float32), np.eye(2, dtype=np.float32), batch=5)
    assert fn._cache_size() == 1


def test_no_latents_give_an_empty_table_and_numpy_ints_are_a_batch():
    u = _uncertainty()
    actions = np.eye(2, dtype=np.float32)
    assert np.asarray(u.score_all_actions(np.zeros((0, 6), np.float32), actions)).shape == (0, 2)
    feat = np.random.default_rng(3).normal(size=(11, 6)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(u.score_all_actions(feat, actions, batch=np.int64(4))),
                                  np.asarray(u.score_all_actions(feat, actions, batch=4)))


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "8"])
def test_a_bad_batch_is_refused(bad):
    with pytest.raises(ValueError, match="batch must be a positive int"):
        _uncertainty().score_all_actions(np.zeros((4, 6), np.float32), np.eye(2, dtype=np.float32), batch=bad)
