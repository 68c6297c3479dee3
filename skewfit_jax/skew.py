"""Skew weighting: importance-sampled density, p^alpha weights, skewed sampling.

This is the core of Skew-Fit (paper Sec. 4, appendix E.7; docs/settings.md, 'Density estimate', 'Skew weights'):

    log p̂(x)  = logsumexp_k [log p(z_k) + log p(x|z_k) - log q(z_k|x)] - log K
    v_n        = alpha * log p̂(x_n)            over the valid slots of a buffer
    log w_n    = v_n - logsumexp(v)            (normalised in log space)
    p_skewed   = categorical(w)                sampled with replacement through a
                                               cached CDF and `searchsorted`

Shapes:  N buffer slots, K importance samples, B samples drawn.
    log_importance_weights  [..., K] float
    log_density             [N] float          (log p̂ of each slot)
    valid_mask              [N] bool
    skew log-weights / CDF  [N] float32
    sampled indices         [B] int32

All functions are pure and jit/vmap-able. Arguments that are concrete (not traced)
are validated eagerly and raise `ValueError` naming the argument, the value and the
allowed range. Under `jit`/`vmap` the values are tracers and cannot be checked
there: callers validate static configuration up front (`validate_alpha`,
`validate_batch_size`), and `count_nonfinite` lets a host loop fail loudly on
non-finite densities instead of sampling from garbage.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

DensityEstimator = Literal["logmeanexp", "mean_log_weight"]
DENSITY_ESTIMATORS: tuple[str, ...] = ("logmeanexp", "mean_log_weight")


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def validate_alpha(alpha) -> None:
    """Raise unless every alpha (scalar or array) is finite and in [-1, 0]."""
    if not _is_concrete(alpha):
        return
    values = np.asarray(alpha, dtype=np.float64).reshape(-1)
    bad = values[~np.isfinite(values) | (values < -1.0) | (values > 0.0)]
    if bad.size:
        raise ValueError(
            f"alpha={bad[0]!r} is outside the allowed range [-1, 0] "
            "(Skew-Fit uses alpha in [-1, 0); alpha = 0 is plain MLE / RIG)"
        )


def validate_batch_size(batch_size) -> None:
    if not isinstance(batch_size, (int, np.integer)) or isinstance(batch_size, bool):
        raise ValueError(f"batch_size={batch_size!r} must be a positive Python int")
    if batch_size <= 0:
        raise ValueError(f"batch_size={batch_size!r} must be >= 1")


def importance_log_density(
    log_importance_weights: jax.Array, estimator: DensityEstimator = "logmeanexp"
) -> jax.Array:
    """log p̂(x) from K log importance weights log p(z_k) + log p(x|z_k) - log q(z_k|x).

    Args:
      log_importance_weights: [..., K] float, K >= 1 samples on the last axis.
      estimator: "logmeanexp" (the paper, appendix E.7: an unbiased estimate of
        p(x) in probability space) or "mean_log_weight" (the authors' release: the
        mean of the K log-weights, i.e. a K-sample ELBO, a lower bound on log p(x)).
    Returns:
      [...] float, the estimated log-density per example.
    """
    if estimator not in DENSITY_ESTIMATORS:
        raise ValueError(
            f"estimator={estimator!r} is not one of {DENSITY_ESTIMATORS}"
        )
    num_samples = log_importance_weights.shape[-1]
    if num_samples < 1:
        raise ValueError("log_importance_weights must have K >= 1 samples on its last axis")
    if estimator == "logmeanexp":
        return jax.nn.logsumexp(log_importance_weights, axis=-1) - jnp.log(num_samples)
    return jnp.mean(log_importance_weights, axis=-1)


def count_nonfinite(log_density: jax.Array, valid_mask: jax.Array) -> jax.Array:
    """Number of valid slots whose log-density is NaN or ±inf. [] int32."""
    return jnp.sum(valid_mask & ~jnp.isfinite(log_density)).astype(jnp.int32)


def skew_log_weights(
    log_density: jax.Array, alpha: jax.Array | float, valid_mask: jax.Array
) -> jax.Array:
    """Normalised log-weights of p_skewed(x_n) ∝ p̂(x_n)^alpha over the valid slots.

    Args:
      log_density: [N] float, log p̂ of every slot (anything in invalid slots). Cast to
        float32 first; concrete inputs are validated after the cast, so a float64 value
        that overflows float32 (e.g. -1e39) is rejected instead of becoming -inf.
      alpha: [] float in [-1, 0]. alpha = 0 gives exactly equal weights.
      valid_mask: [N] bool, False for empty or not-yet-scored slots (weight 0).
    Returns:
      [N] float32: log w_n, -inf on invalid slots. With at least one valid slot the
      weights sum to 1 within float32 rounding for ANY finite input: v = alpha · log p̂ is
      shifted by its maximum over the valid slots before normalising (the largest weight
      is exactly exp(0 - log Σ exp(v - v_max))), so values of huge magnitude or ties
      (1e30 everywhere) stay exact. With no valid slot (possible only under jit; concrete
      inputs are rejected) every entry is -inf: all weights 0, never NaN;
      `num_valid_slots` tells that state apart.
    """
    validate_alpha(alpha)
    log_density = jnp.asarray(log_density, jnp.float32)
    if _is_concrete(valid_mask) and not np.any(np.asarray(valid_mask)):
        raise ValueError("valid_mask has no valid slot: cannot build a distribution over zero states")
    if _is_concrete(log_density) and _is_concrete(valid_mask):
        ld = np.asarray(log_density)
        vm = np.asarray(valid_mask, dtype=bool)
        bad = ~np.isfinite(ld) & vm
        if bad.any():
            index = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"log_density[{index}]={float(ld[index])!r} (as float32) is not finite "
                f"({int(bad.sum())} valid slots are non-finite); log-densities must be finite float32 values"
            )
    alpha = jnp.asarray(alpha, jnp.float32)
    # jnp.where (not multiplication by the mask) so garbage in invalid slots never leaks.
    exponents = jnp.where(valid_mask, alpha * jnp.where(valid_mask, log_density, 0.0), -jnp.inf)
    largest = jnp.max(exponents)  # -inf when no slot is valid
    shifted = jnp.where(valid_mask, exponents - jnp.where(jnp.isfinite(largest), largest, 0.0), -jnp.inf)
    log_normaliser = jnp.log(jnp.sum(jnp.exp(shifted)))  # >= 0 with a valid slot, -inf without
    return jnp.where(valid_mask & jnp.isfinite(log_normaliser), shifted - log_normaliser, -jnp.inf)


def num_valid_slots(valid_mask: jax.Array) -> jax.Array:
    """[] int32: slots that can carry weight. 0 means the skewed distribution is empty
    (`skew_log_weights` then returns all -inf and `sample_indices` slot 0): callers
    report it and refuse to use such weights."""
    return jnp.sum(valid_mask).astype(jnp.int32)


def skew_cdf(log_weights: jax.Array) -> jax.Array:
    """Cumulative weights for `sample_indices`; cache it at refresh time. [N] -> [N] float32.

    A float32 `cumsum` over 100K slots is not monotone (XLA's parallel prefix sums
    round differently along the array), so a zero-weight slot could get a sliver of
    probability. Here the running maximum is taken over the positive-weight slots only:
    the result never decreases, and a slot of weight 0 repeats its predecessor's value
    EXACTLY, so `sample_indices` can never return it. The last entry is ~1 (rounding),
    which `sample_indices` accounts for by scaling its uniforms by `cdf[-1]`.
    """
    weights = jnp.exp(log_weights.astype(jnp.float32))
    return monotone_cdf(weights)


def monotone_cdf(weights: jax.Array) -> jax.Array:
    """[N] non-negative weights -> [N] float32 cumulative sums that never decrease and do
    not move at zero-weight slots (see `skew_cdf`). Exact for integer-valued weights with
    a total below 2^24 (e.g. a validity mask)."""
    weights = weights.astype(jnp.float32)
    running = jnp.cumsum(weights)
    return jax.lax.cummax(jnp.where(weights > 0, running, 0.0))


def sample_indices(rng: jax.Array, cdf: jax.Array, batch_size: int) -> jax.Array:
    """Draw `batch_size` slot indices with replacement from the weights behind `cdf`.

    O(B log N): B uniforms searched in the cached CDF. With a CDF from `skew_cdf` /
    `monotone_cdf` a slot of weight 0 is never returned: with side="right" the first
    index whose cumulative weight exceeds u·total has positive weight, and a uniform
    that rounds up to the total goes to the last slot of positive weight (not slot N-1).

    Args:
      rng: PRNG key.
      cdf: [N] float32 from `skew_cdf` (or `monotone_cdf`).
      batch_size: B >= 1 (static).
    Returns:
      [B] int32 indices into the N slots (slot 0 if the CDF is all zero).
    """
    validate_batch_size(batch_size)
    uniforms = jax.random.uniform(rng, (batch_size,), dtype=cdf.dtype)
    return slots_at(cdf, uniforms * cdf[-1])


def sample_index_blocks(keys: jax.Array, cdf: jax.Array, batch_size: int) -> jax.Array:
    """`sample_indices(key, cdf, batch_size)` for every key of keys [T] in ONE search:
    [T, B] int32, row t equal to `sample_indices(keys[t], cdf, batch_size)` exactly. Draw the
    indices of a whole training loop up front this way instead of searching inside it (a
    search per step is a loop of log2 N small steps; one search over T · B targets is not)."""
    validate_batch_size(batch_size)
    uniforms = jax.vmap(lambda key: jax.random.uniform(key, (batch_size,), dtype=cdf.dtype))(keys)
    return slots_at(cdf, (uniforms * cdf[-1]).reshape(-1)).reshape(uniforms.shape)


def slots_at(cdf: jax.Array, targets: jax.Array) -> jax.Array:
    """Inverse CDF: [B] targets in [0, cdf[-1]] -> [B] int32 slots, the first slot whose
    cumulative weight exceeds the target; a target equal to the total (a uniform that
    rounded up) maps to the last slot of positive weight."""
    indices = jnp.searchsorted(cdf, targets, side="right")
    last_positive = jnp.searchsorted(cdf, cdf[-1], side="left")  # the slot that reached the total
    return jnp.minimum(indices, last_positive).astype(jnp.int32)


def skewed_sample(
    rng: jax.Array, log_density: jax.Array, alpha, valid_mask: jax.Array, batch_size: int
) -> jax.Array:
    """Convenience: weights, CDF and B indices in one call. [N] -> [B] int32."""
    return sample_indices(rng, skew_cdf(skew_log_weights(log_density, alpha, valid_mask)), batch_size)

