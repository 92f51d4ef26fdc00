"""The decoder's sub-pixel transposed convolution equals Flax's ConvTranspose (values, gradients,
parameter names and initialisation), so checkpoints and results do not change."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

import unisafe_jax.world_model as wm
from hypothesis import given, settings
from hypothesis import strategies as st

from unisafe_jax.world_model.networks import ConvDecoder, ConvTranspose2x


@settings(max_examples=8, deadline=None)
@given(h=st.integers(1, 6), w=st.integers(1, 6), cin=st.integers(1, 4), cout=st.integers(1, 4),
       bias=st.booleans(), seed=st.integers(0, 100))
def test_matches_flax_conv_transpose(h, w, cin, cout, bias, seed):
    key = jax.random.PRNGKey(seed)
    x = jax.random.normal(key, (2, h, w, cin))
    ref_mod = nn.ConvTranspose(cout, (4, 4), strides=(2, 2), padding="SAME", use_bias=bias)
    params = ref_mod.init(jax.random.fold_in(key, 1), x)
    params = jax.tree.map(lambda a: a + 0.5 * jax.random.normal(jax.random.fold_in(key, 2), a.shape), params)
    mod = ConvTranspose2x(cout, use_bias=bias)
    np.testing.assert_allclose(mod.apply(params, x), ref_mod.apply(params, x), rtol=1e-5, atol=1e-5)
    loss = lambda m: (lambda p, xx: jnp.sum(jnp.sin(m.apply(p, xx))))
    g_ref = jax.grad(loss(ref_mod), argnums=(0, 1))(params, x)
    g = jax.grad(loss(mod), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    init_ref = ref_mod.init(jax.random.fold_in(key, 3), x)
    init = mod.init(jax.random.fold_in(key, 3), x)
    assert jax.tree.structure(init) == jax.tree.structure(init_ref)
    for a, b in zip(jax.tree.leaves(init), jax.tree.leaves(init_ref)):
        np.testing.assert_array_equal(a, b)


def test_decoder_parameter_paths_unchanged():
    dec = ConvDecoder(depth=4, size=16, channels=3)
    p = dec.init(jax.random.PRNGKey(0), jnp.zeros((1, 8)))["params"]
    names = sorted(k for k in p if k.startswith("ConvTranspose"))
    assert names == ["ConvTranspose_0", "ConvTranspose_1"]
    assert p["ConvTranspose_0"]["kernel"].shape == (4, 4, 8, 4) and "bias" not in p["ConvTranspose_0"]
    assert p["ConvTranspose_1"]["kernel"].shape == (4, 4, 4, 3) and p["ConvTranspose_1"]["bias"].shape == (3,)
    assert dec.apply({"params": p}, jnp.zeros((2, 8))).shape == (2, 16, 16, 3)


def test_patch_convs_match_flax_kernel2_convs():
    """Kernel-2 stride-2 layers as reshapes + matmuls: the same parameters and outputs (and
    gradients) as Flax's nn.Conv / nn.ConvTranspose of kernel 2, stride 2."""
    import flax.linen as fnn

    from unisafe_jax.world_model.networks import PatchConv, PatchConvTranspose

    x = jax.random.normal(jax.random.PRNGKey(0), (3, 8, 8, 5))
    for ours, ref in ((PatchConv(7), fnn.Conv(7, (2, 2), strides=(2, 2), padding="SAME", use_bias=False)),
                      (PatchConvTranspose(7), fnn.ConvTranspose(7, (2, 2), strides=(2, 2), padding="SAME"))):
        p = ref.init(jax.random.PRNGKey(1), x)
        p = jax.tree_util.tree_map(lambda v: v + 0.1 * jax.random.normal(jax.random.PRNGKey(2), v.shape), p)
        np.testing.assert_allclose(np.asarray(ours.apply(p, x)), np.asarray(ref.apply(p, x)), atol=1e-5)
        g1 = jax.grad(lambda q: jnp.sum(ours.apply(q, x) ** 2))(p)
        g2 = jax.grad(lambda q: jnp.sum(ref.apply(q, x) ** 2))(p)
        for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_kernel2_world_model_trains():
    """A world model with cnn_kernel=2 (patch convs) builds, encodes and decodes at its image size."""
    cfg = wm.world_model_preset("smoke", (("image", (32, 32, 3), "uint8"),), 3, cnn_kernel=2)
    params = wm.init_world_model(cfg, jax.random.PRNGKey(0))
    assert params["encoder"]["ConvEncoder_0"]["Conv_0"]["kernel"].shape == (2, 2, 3, cfg.cnn_depth)
    img = jnp.zeros((2, 32, 32, 3), jnp.uint8)
    e = wm.encode(params, cfg, {"image": img})
    out = wm.decode(params, cfg, jnp.zeros((2, wm.feat_dim(cfg))))["image"]
    assert e.shape[0] == 2 and out.shape == (2, 32, 32, 3)
