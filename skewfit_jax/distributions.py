"""Diagonal Gaussian log-densities shared by the VAEs and the density estimate.

Shapes: x, mean, log_var broadcast to [..., D]; results are [...] (summed over D).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# A Python float, not a device computation: importing this module must not start JAX's backend
# (XLA reads XLA_FLAGS when it starts). In float32 it is the value jnp.log(2π) gave.
LOG_2PI = math.log(2.0 * math.pi)


def diag_gaussian_log_prob(x: jax.Array, mean: jax.Array, log_var: jax.Array) -> jax.Array:
    """log N(x; mean, diag(exp(log_var))), summed over the last axis."""
    return -0.5 * jnp.sum(LOG_2PI + log_var + jnp.square(x - mean) * jnp.exp(-log_var), axis=-1)


def standard_normal_log_prob(z: jax.Array) -> jax.Array:
    """log N(z; 0, I), summed over the last axis."""
    return -0.5 * jnp.sum(LOG_2PI + jnp.square(z), axis=-1)


def reparameterised_sample(rng: jax.Array, mean: jax.Array, log_var: jax.Array, num_samples: int) -> jax.Array:
    """[..., D] -> [num_samples, ..., D] samples mean + exp(log_var / 2) * eps."""
    eps = jax.random.normal(rng, (num_samples,) + mean.shape, mean.dtype)
    return mean + jnp.exp(0.5 * log_var) * eps


def diag_gaussian_kl_to_standard_normal(mean: jax.Array, log_var: jax.Array) -> jax.Array:
    """KL(N(mean, exp(log_var)) || N(0, I)), summed over the last axis."""
    return 0.5 * jnp.sum(jnp.exp(log_var) + jnp.square(mean) - 1.0 - log_var, axis=-1)
