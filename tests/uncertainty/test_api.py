"""``Uncertainty.score_all_actions``: every action for every latent, in fixed-size chunks."""

import dataclasses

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


def test_score_in_batches_compiles_once_for_a_ragged_last_chunk():
    from unisafe_jax.uncertainty.interface import jitted_pure, score_in_batches

    u = _uncertainty("jrd")
    fn = jitted_pure(u.method, u.model_config)
    fn.clear_cache()
    rng = np.random.default_rng(4)
    feat = rng.normal(size=(23, 6)).astype(np.float32)
    act = np.eye(2, dtype=np.float32)[rng.integers(0, 2, 23)]
    out = score_in_batches(u, feat, act, batch=5)           # 5 + 5 + 5 + 5 + 3 (padded to 5)
    assert fn._cache_size() == 1
    np.testing.assert_allclose(out, np.asarray(u.score(feat, act)), rtol=1e-5, atol=1e-5)
    assert score_in_batches(u, feat[:0], act[:0]).shape == (0,)


def test_apply_in_chunks_pads_numpy_and_jax_rows_alike():
    import jax.numpy as jnp

    from unisafe_jax.uncertainty.interface import apply_in_chunks

    seen = []

    def fn(x, y):
        seen.append(x.shape[0])
        return x[:, 0] * 10 + y
    x = np.arange(14, dtype=np.float32).reshape(7, 2)
    y = jnp.arange(7, dtype=jnp.float32)
    out = np.asarray(apply_in_chunks(fn, x, y, batch=3))
    np.testing.assert_array_equal(out, x[:, 0] * 10 + np.arange(7))
    assert seen == [3, 3, 3]                                # the last chunk (1 row) padded to 3
    assert np.asarray(apply_in_chunks(fn, x[:2], y[:2], batch=3)).shape == (2,) and seen[-1] == 2
    # rows of any trailing shape; numpy results stay numpy
    cube = np.arange(5 * 2 * 3, dtype=np.float32).reshape(5, 2, 3)
    got = apply_in_chunks(lambda c: c.sum(-1), cube, batch=2)
    assert isinstance(got, np.ndarray)
    np.testing.assert_array_equal(got, cube.sum(-1))


def test_apply_in_chunks_refuses_rows_that_do_not_match_and_a_bad_batch():
    from unisafe_jax.uncertainty.interface import apply_in_chunks, score_in_batches

    with pytest.raises(ValueError, match="one number of rows"):
        apply_in_chunks(lambda a, b: a, np.zeros((7, 2)), np.zeros((6, 2)), batch=3)
    for bad in (0, -2, True):
        with pytest.raises(ValueError, match="batch must be a positive int"):
            apply_in_chunks(lambda a: a, np.zeros((7, 2)), batch=bad)
    with pytest.raises(ValueError, match="7 latents but 6 actions"):   # padded alike, it would score silently
        score_in_batches(_uncertainty(), np.zeros((7, 6), np.float32), np.zeros((6, 2), np.float32), batch=3)


def test_a_loaded_ensemble_lives_on_the_device(tmp_path):
    """Numpy parameters would be copied to the device on every scoring call (the grid pass of an
    H100 evaluation: 1.28 s instead of 0.13 s in 256-latent chunks)."""
    u = dataclasses.replace(_uncertainty(), epsilon_hat=1.5)
    u.save(tmp_path / "u")
    back = Uncertainty.load(tmp_path / "u")
    leaves = jax.tree.leaves(back.params)
    assert leaves and all(isinstance(x, jax.Array) for x in leaves)
    feat = np.random.default_rng(5).normal(size=(9, 6)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(back.score_all_actions(feat, np.eye(2, dtype=np.float32))),
                               np.asarray(u.score_all_actions(feat, np.eye(2, dtype=np.float32))), rtol=1e-6)
