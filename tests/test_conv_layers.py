"""skewfit_jax.conv_layers: slices + matmuls compute what flax's VALID convs compute."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skewfit_jax import conv_layers

# (input size, in channels, out channels, kernel, stride, transposed): the conv VAE's six layers
LAYERS = [(48, 3, 16, 5, 3, False), (15, 16, 32, 3, 2, False), (7, 32, 64, 3, 2, False),
          (3, 64, 32, 3, 2, True), (7, 32, 16, 3, 2, True), (15, 16, 3, 6, 3, True)]


def _modules(out_channels, kernel, stride, transposed):
    if transposed:
        return (nn.ConvTranspose(out_channels, (kernel, kernel), strides=(stride, stride), padding="VALID"),
                conv_layers.MatmulConvTranspose(out_channels, kernel, stride))
    return (nn.Conv(out_channels, (kernel, kernel), strides=(stride, stride), padding="VALID"),
            conv_layers.MatmulConv(out_channels, kernel, stride))


@pytest.mark.parametrize("size,cin,cout,kernel,stride,transposed",
                         [pytest.param(*layer, marks=() if i == 0 else pytest.mark.slow)  # the first conv
                          for i, layer in enumerate(LAYERS)])
def test_matches_flax_forward_gradient_and_init(size, cin, cout, kernel, stride, transposed):
    key_x, key_p, key_g = jax.random.split(jax.random.PRNGKey(size * 100 + kernel), 3)
    x = jax.random.normal(key_x, (3, 2, size, size, cin))  # two leading batch dims
    reference, mine = _modules(cout, kernel, stride, transposed)
    params = reference.init(key_p, x)
    assert jax.tree.all(jax.tree.map(lambda a, b: a.shape == b.shape and bool(jnp.all(a == b)),
                                     params, mine.init(key_p, x)))  # same names, shapes, initialiser
    params = jax.tree.map(lambda a: a + 0.1 * jax.random.normal(key_g, a.shape), params)  # nonzero bias
    with jax.default_matmul_precision("highest"):
        expected, got = reference.apply(params, x), mine.apply(params, x)
        assert got.shape == expected.shape
        np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-4, atol=1e-4)
        probe = jax.random.normal(key_g, expected.shape)
        grad = lambda module: jax.grad(lambda p, v: jnp.sum(module.apply(p, v) * probe), argnums=(0, 1))(params, x)
        for a, b in zip(jax.tree.leaves(grad(reference)), jax.tree.leaves(grad(mine))):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-3)


def test_vmapped_over_kernels_equals_one_run_at_a_time():
    """The learner's case: one kernel per run (vmap over params and inputs)."""
    key_x, key_k = jax.random.split(jax.random.PRNGKey(7))
    x = jax.random.normal(key_x, (4, 5, 15, 15, 16))  # [runs, B, H, W, C]
    kernels = jax.random.normal(key_k, (4, 6, 6, 16, 3))
    with jax.default_matmul_precision("highest"):
        batched = jax.vmap(lambda a, k: conv_layers.conv_transpose2d_valid(a, k, 3))(x, kernels)
        single = jnp.stack([conv_layers.conv_transpose2d_valid(x[r], kernels[r], 3) for r in range(4)])
    np.testing.assert_allclose(np.asarray(batched), np.asarray(single), rtol=1e-5, atol=1e-5)
    assert batched.shape == (4, 5, 48, 48, 3)


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="kernel.shape"):
        conv_layers.conv2d_valid(jnp.zeros((1, 9, 9, 3)), jnp.zeros((3, 2, 3, 4)), 1)
    with pytest.raises(ValueError, match="C = kernel.shape"):
        conv_layers.conv2d_valid(jnp.zeros((1, 9, 9, 2)), jnp.zeros((3, 3, 3, 4)), 1)
    with pytest.raises(ValueError, match="smaller than"):
        conv_layers.conv2d_valid(jnp.zeros((1, 2, 2, 3)), jnp.zeros((3, 3, 3, 4)), 1)
    with pytest.raises(ValueError, match="stride"):
        conv_layers.conv_transpose2d_valid(jnp.zeros((1, 4, 4, 3)), jnp.zeros((2, 2, 3, 4)), 3)
