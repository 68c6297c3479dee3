"""#Exploration (Tang et al. 2017): SimHash counts of latents and the bonus β / √n.

    φ(z) = sgn(A z) ∈ {−1, 1}^k,  A ∈ R^{k×Z} drawn N(0, 1) once per run
    bonus(z) = β / √n(φ(z)),       n = how many written buffer slots share z's code

A code is the k sign bits packed into an int32 (bit i set where (A z)_i > 0; a zero
projection counts as negative), so the table of counts is a dense [2^k] vector. The counts
are recomputed from the buffer's current latents at every SAC phase (`buffer_counts`), so
after a latent refresh they hold the re-encoded latents only. The authors' code (jcoreyes/erl)
adds each refresh's codes to the old counts without clearing them, so stale latents pile up;
this is the count of the buffer as it is.

Shapes: Z latent dim, k bits, N buffer slots.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from skewfit_jax import replay as replay_lib
from skewfit_jax._validate import check_float, check_int
from skewfit_jax.method import Method, stream_key


@dataclasses.dataclass(frozen=True)
class CountConfig:
    """bits: k, the SimHash code length (the authors' config: 16); scale: β (the authors'
    config: 0.01, from their sweep of 0.01 / 0.1 / 1 / 10)."""

    bits: int = 16
    scale: float = 0.01

    def __post_init__(self):
        check_int("CountConfig", "bits", self.bits, low=1, high=24)
        check_float("CountConfig", "scale", self.scale, 0.0, low_open=True)


def init_projection(rng, bits: int, latent_dim: int) -> jax.Array:
    """A [k, Z] float32, entries N(0, 1)."""
    return jax.random.normal(rng, (bits, latent_dim), jnp.float32)


def hash_codes(projection: jax.Array, latents: jax.Array) -> jax.Array:
    """latents [..., Z] -> codes [...] int32 in [0, 2^k): the sign bits of A z, packed."""
    positive = (latents @ projection.T) > 0.0  # [..., k]
    weights = jnp.left_shift(jnp.int32(1), jnp.arange(projection.shape[0], dtype=jnp.int32))
    return jnp.sum(jnp.where(positive, weights, 0), axis=-1).astype(jnp.int32)


def buffer_counts(projection: jax.Array, latents: jax.Array, written: jax.Array) -> jax.Array:
    """[2^k] int32: how many of the written slots (latents [N, Z], written [N] bool) have each code."""
    codes = hash_codes(projection, latents)
    return jax.ops.segment_sum(written.astype(jnp.int32), codes, num_segments=2 ** projection.shape[0])


def count_bonus(projection: jax.Array, counts: jax.Array, latents: jax.Array, scale: float) -> jax.Array:
    """latents [..., Z] -> β / √max(n, 1) [...] float32 (a code never written counts as 1)."""
    n = counts[hash_codes(projection, latents)]
    return scale / jnp.sqrt(jnp.maximum(n, 1).astype(jnp.float32))


# ----------------------------------------------------------------------------- the method (`skewfit_jax.method`)


def init_state(spec, model_state, rng) -> dict:
    """{"count_projection": the run's SimHash matrix [k, Z]}."""
    return {"count_projection": init_projection(stream_key(rng, 0), spec.config.count.bits, spec.model.latent_dim)}


def bonus(spec, run):
    """(state, batches) -> β / √n(code(z′)) [k, B], the counts taken once, from the buffer as
    the SAC phase finds it."""
    counts = buffer_counts(run.baseline["count_projection"], replay_lib.flat_latents(run.replay),
                           replay_lib.written_mask(run.replay).reshape(-1))
    return lambda state, batches: count_bonus(state["count_projection"], counts, batches.z_next,
                                              spec.config.count.scale)


METHOD = Method(name="count", init_state=init_state, bonus=bonus)  # LearnerConfig(exploration_bonus="count")
