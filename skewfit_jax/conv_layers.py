"""VALID-padded strided convolutions and transposed convolutions as slices + matmuls.

Why. The learner `vmap`s the VAE over runs (alpha × seed), so every convolution has a
batched kernel. JAX lowers a conv with a batched kernel to a grouped convolution
(`feature_group_count` = number of runs), and on the GPU cuDNN picks its algorithm for
those tiny grouped convs (3 → 16 channels, 48×48 images) by autotuning at compile time:
slow to compile, and slow to run when autotuning is off. Written as strided slices and
one `einsum` per layer, a batched kernel becomes a batched matrix product (dot_general
with a batch dimension), which XLA handles the same on every backend. The functions here
compute exactly what flax's `nn.Conv` / `nn.ConvTranspose` (padding="VALID", no
dilation, one group) compute, with the same parameter names, shapes and initialisers,
so parameters are interchangeable (`tests/test_conv_layers.py` checks both, forward and
gradients).

Shapes (B batch dims, k kernel size, s stride, C in / O out channels):
    conv2d_valid            x [*B, H, W, C], kernel [k, k, C, O] -> [*B, (H − k)//s + 1, (W − k)//s + 1, O]
        out[i, j] = Σ_{a, b, c} x[s·i + a, s·j + b, c] · kernel[a, b, c]
    conv_transpose2d_valid  x [*B, H, W, C], kernel [k, k, C, O] -> [*B, (H − 1)·s + k, (W − 1)·s + k, O]
        (k ≥ s)             out[s·i + a, s·j + b] += Σ_c x[i, j, c] · kernel[k − 1 − a, k − 1 − b, c]
        (flax's `lax.conv_transpose` without `transpose_kernel`: a correlation of the
        s-dilated input, hence the flipped kernel), computed as one product
        x @ kernel → [*B, H, W, k', k', O] (kernel zero-padded to k' = s·⌈k / s⌉) and an
        overlap-add of its ⌈k / s⌉² blocks of s×s pixels.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp


def _check(x: jax.Array, kernel: jax.Array, stride: int) -> None:
    if kernel.ndim != 4 or kernel.shape[0] != kernel.shape[1]:
        raise ValueError(f"kernel.shape={kernel.shape} must be [k, k, C, O]")
    if x.ndim < 3 or x.shape[-1] != kernel.shape[2]:
        raise ValueError(f"x.shape={x.shape} must be [*B, H, W, C] with C = kernel.shape[2] = {kernel.shape[2]}")
    if not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride={stride!r} must be an int >= 1")


def conv2d_valid(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """VALID strided convolution (cross-correlation, as nn.Conv). Shapes in the module doc."""
    _check(x, kernel, stride)
    k = kernel.shape[0]
    height, width = x.shape[-3], x.shape[-2]
    if height < k or width < k:
        raise ValueError(f"x.shape={x.shape}: the image is smaller than the {k}×{k} kernel")
    out_h, out_w = (height - k) // stride + 1, (width - k) // stride + 1
    span_h, span_w = stride * (out_h - 1) + 1, stride * (out_w - 1) + 1
    patches = jnp.stack([x[..., a:a + span_h:stride, b:b + span_w:stride, :]
                         for a in range(k) for b in range(k)], axis=-2)  # [*B, out_h, out_w, k·k, C]
    return jnp.einsum("...pc,pco->...o", patches, kernel.reshape(k * k, kernel.shape[2], kernel.shape[3]))


def conv_transpose2d_valid(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """VALID strided transposed convolution (as nn.ConvTranspose). Shapes in the module doc."""
    _check(x, kernel, stride)
    k, s = kernel.shape[0], stride
    if k < s:
        raise ValueError(f"kernel size {k} < stride {s} (gaps between output blocks) is not supported")
    blocks = math.ceil(k / s)
    padded = blocks * s
    flipped = kernel[::-1, ::-1]
    flipped = jnp.pad(flipped, ((0, padded - k), (0, padded - k), (0, 0), (0, 0)))  # [k', k', C, O]
    contributions = jnp.einsum("...hwc,abco->...hwabo", x, flipped)  # [*B, H, W, k', k', O]
    *batch, height, width = x.shape[:-1]
    out_channels = kernel.shape[3]
    contributions = contributions.reshape(*batch, height, width, blocks, s, blocks, s, out_channels)
    batch_pad = [(0, 0)] * len(batch)

    def placed_block(qa: int, qb: int) -> jax.Array:  # [*B, (H + blocks − 1)·s, (W + blocks − 1)·s, O]
        block = contributions[..., qa, :, qb, :, :]  # [*B, H, W, s, s, O]
        block = jnp.moveaxis(block, -3, -4).reshape(*batch, height * s, width * s, out_channels)
        return jnp.pad(block, batch_pad + [(qa * s, (blocks - 1 - qa) * s), (qb * s, (blocks - 1 - qb) * s), (0, 0)])

    out = sum(placed_block(qa, qb) for qa in range(blocks) for qb in range(blocks))
    return out[..., :(height - 1) * s + k, :(width - 1) * s + k, :]


class _MatmulConvLayer(nn.Module):
    """Parameters as flax's nn.Conv / nn.ConvTranspose create them: "kernel" [k, k, C, O]
    (lecun-normal) and "bias" [O] (zeros); `_op` is the convolution."""

    features: int
    kernel_size: int
    stride: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (self.kernel_size, self.kernel_size, x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return self._op(x, kernel, self.stride) + bias


class MatmulConv(_MatmulConvLayer):
    """Drop-in for `nn.Conv(features, (k, k), strides=(s, s), padding="VALID")`: same params."""

    _op = staticmethod(conv2d_valid)


class MatmulConvTranspose(_MatmulConvLayer):
    """Drop-in for `nn.ConvTranspose(features, (k, k), strides=(s, s), padding="VALID")`
    (k ≥ s): same params."""

    _op = staticmethod(conv_transpose2d_valid)
