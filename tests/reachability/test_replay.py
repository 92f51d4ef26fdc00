import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.reachability.replay import replay_add, replay_init, replay_sample


def _rows(start, n):
    x = jnp.arange(start, start + n, dtype=jnp.float32)
    return {"x": x, "v": jnp.stack([x, -x], -1)}


def test_wraparound_order_and_size():
    rb = replay_init({"x": jnp.zeros(()), "v": jnp.zeros(2)}, capacity=5)
    rb = replay_add(rb, _rows(0, 3))
    assert int(rb.size) == 3 and int(rb.pos) == 3
    rb = replay_add(rb, _rows(3, 4))          # rows 3..6; 5, 6 overwrite slots 0, 1
    assert int(rb.size) == 5 and int(rb.pos) == 2
    np.testing.assert_array_equal(np.asarray(rb.data["x"]), [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(np.asarray(rb.data["v"][:, 1]), [-5, -6, -2, -3, -4])


def test_add_more_than_capacity_keeps_newest():
    rb = replay_init({"x": jnp.zeros(()), "v": jnp.zeros(2)}, capacity=4)
    rb = replay_add(rb, _rows(0, 1))
    rb = replay_add(rb, _rows(1, 10))          # rows 1..10, only 7..10 survive
    assert int(rb.size) == 4 and int(rb.pos) == (1 + 10) % 4
    # as if added one by one: row r sits in slot r % 4
    np.testing.assert_array_equal(np.asarray(rb.data["x"]), [8, 9, 10, 7])


def test_sample_only_valid_rows_and_jittable():
    rb = replay_init({"x": jnp.zeros(()), "v": jnp.zeros(2)}, capacity=100)
    rb = jax.jit(replay_add)(rb, _rows(1, 7))
    s = jax.jit(replay_sample, static_argnums=2)(rb, jax.random.PRNGKey(0), 500)
    xs = np.asarray(s["x"])
    assert set(np.unique(xs)) == set(range(1, 8))
    np.testing.assert_array_equal(np.asarray(s["v"][:, 0]), xs)
