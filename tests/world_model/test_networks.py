"""The decoder's sub-pixel transposed convolution equals Flax's ConvTranspose (values, gradients,
parameter names and initialisation), so checkpoints and results do not change."""

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


# --- the patches conv path (issue 32: vmapped seeds without grouped convolutions) ---------------

@settings(max_examples=4, deadline=None)
@given(h=st.integers(1, 9), w=st.integers(1, 9), cin=st.integers(1, 4), cout=st.integers(1, 4),
       k=st.sampled_from([3, 4]), seed=st.integers(0, 100))
def test_patches_conv_matches_flax_conv(h, w, cin, cout, k, seed):
    """StridedConv(impl="patches") (im2col by strided slices + one matmul) equals Flax's nn.Conv with
    stride 2, SAME padding, no bias: outputs, gradients, parameter tree and initialisation."""
    from unisafe_jax.world_model.networks import StridedConv

    key = jax.random.PRNGKey(seed)
    x = jax.random.normal(key, (2, h, w, cin))
    ref_mod = nn.Conv(cout, (k, k), strides=(2, 2), padding="SAME", use_bias=False)
    params = ref_mod.init(jax.random.fold_in(key, 1), x)
    for impl in ("patches", "xla"):
        mod = StridedConv(cout, k, impl)
        np.testing.assert_allclose(mod.apply(params, x), ref_mod.apply(params, x), rtol=1e-5, atol=1e-5)
        loss = lambda m: (lambda p, xx: jnp.sum(jnp.sin(m.apply(p, xx))))
        g_ref = jax.grad(loss(ref_mod), argnums=(0, 1))(params, x)
        g = jax.grad(loss(mod), argnums=(0, 1))(params, x)
        for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
        init = mod.init(jax.random.fold_in(key, 3), x)
        init_ref = ref_mod.init(jax.random.fold_in(key, 3), x)
        assert jax.tree.structure(init) == jax.tree.structure(init_ref)
        for a, b in zip(jax.tree.leaves(init), jax.tree.leaves(init_ref)):
            np.testing.assert_array_equal(a, b)


@settings(max_examples=3, deadline=None)
@given(h=st.integers(1, 6), w=st.integers(1, 6), cin=st.integers(1, 4), cout=st.integers(1, 4),
       seed=st.integers(0, 100))
def test_patches_conv_transpose_matches_flax(h, w, cin, cout, seed):
    """ConvTranspose2x(impl="patches") equals Flax's 4x4 stride-2 ConvTranspose (values, gradients)."""
    key = jax.random.PRNGKey(seed)
    x = jax.random.normal(key, (2, h, w, cin))
    ref_mod = nn.ConvTranspose(cout, (4, 4), strides=(2, 2), padding="SAME", use_bias=True)
    params = ref_mod.init(jax.random.fold_in(key, 1), x)
    params = jax.tree.map(lambda a: a + 0.5 * jax.random.normal(jax.random.fold_in(key, 2), a.shape), params)
    mod = ConvTranspose2x(cout, use_bias=True, impl="patches")
    np.testing.assert_allclose(mod.apply(params, x), ref_mod.apply(params, x), rtol=1e-5, atol=1e-5)
    loss = lambda m: (lambda p, xx: jnp.sum(jnp.sin(m.apply(p, xx))))
    g_ref = jax.grad(loss(ref_mod), argnums=(0, 1))(params, x)
    g = jax.grad(loss(mod), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def _seed_batch(cfg, seeds: int):
    """S per-seed parameter sets, batches and keys for the world-model loss (stacked)."""
    from tests.world_model.synthetic import moving_dot
    from unisafe_jax.world_model import sampler

    params = [wm.init_world_model(cfg, jax.random.PRNGKey(10 + i)) for i in range(seeds)]
    batches = []
    for i in range(seeds):
        traj = moving_dot(6, t=8, size=cfg.image_size, seed=i)
        data = sampler.device_dataset(cfg, traj)
        batches.append(sampler.sample_windows(data, sampler.valid_starts(traj.length), jax.random.PRNGKey(i), 3, 6))
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
    return stack(params), stack(batches), jax.random.split(jax.random.PRNGKey(99), seeds)


def test_vmapped_patches_loss_and_grads_equal_separate_xla_runs():
    """The world-model loss and its gradients, vmapped over 3 seeds on the patches path, equal each
    seed's own loss / gradients on the lax-conv path (the reference: cuDNN / XLA convolutions)."""
    from unisafe_jax.world_model.model import world_model_loss

    base = wm.world_model_preset("smoke", (("image", (16, 16, 3), "uint8"),), 2, cnn_depth=4)
    params, batch, keys = _seed_batch(base, 3)
    w = jnp.ones(2)
    grad = lambda c: jax.value_and_grad(lambda p, b, k: world_model_loss(p, c, b, k, w)[0])
    patches = dataclasses.replace(base, conv_impl="patches")
    loss_v, g_v = jax.jit(jax.vmap(grad(patches)))(params, batch, keys)
    for i in range(3):
        take = lambda t: jax.tree.map(lambda a: a[i], t)
        loss_i, g_i = jax.jit(grad(dataclasses.replace(base, conv_impl="xla")))(take(params), take(batch), keys[i])
        np.testing.assert_allclose(loss_v[i], loss_i, rtol=1e-5)
        for a, b in zip(jax.tree.leaves(take(g_v)), jax.tree.leaves(g_i)):
            np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-5)


def test_vmapped_training_step_has_no_grouped_convolution():
    """conv_impl "auto" lowers 3 vmapped seeds' training step without a single grouped convolution
    (per-seed kernels under vmap become feature_group_count = 3 convs on the lax path)."""
    from unisafe_jax.world_model.config import conv_impl
    from unisafe_jax.world_model.train import _step_fn, init_train_states, stack_datasets
    from tests.world_model.synthetic import moving_dot

    cfg = wm.world_model_preset("smoke", (("image", (16, 16, 3), "uint8"),), 2, cnn_depth=4)
    assert cfg.conv_impl == "auto" and conv_impl(cfg, True) == "patches" and conv_impl(cfg) == "xla"
    tc = wm.train_preset("smoke", batch_size=2, seq_len=4)
    data, starts, w = stack_datasets(cfg, [moving_dot(4, t=8, seed=i) for i in range(3)])
    state = init_train_states(cfg, tc, jax.random.split(jax.random.PRNGKey(0), 3))
    texts = {}
    for impl in ("auto", "xla"):
        c = dataclasses.replace(cfg, conv_impl=conv_impl(dataclasses.replace(cfg, conv_impl=impl), True))
        texts[impl] = jax.jit(_step_fn(c, tc, True, True)).lower(state, data, starts, w).as_text()
    assert "feature_group_count = 3" in texts["xla"]          # the check can fail
    assert "convolution" not in texts["auto"]
    with pytest.raises(ValueError, match="conv_impl"):
        dataclasses.replace(cfg, conv_impl="cudnn")
