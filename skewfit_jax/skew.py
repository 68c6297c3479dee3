"""Skew weighting: importance-sampled density, p^alpha weights, skewed sampling.

This is the core of Skew-Fit (paper Sec. 4, appendix E.7; SPEC §1.1-1.2):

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
      log_density: [N] float, log p̂ of every slot (anything in invalid slots).
      alpha: [] float in [-1, 0]. alpha = 0 gives exactly equal weights.
      valid_mask: [N] bool, False for empty or not-yet-scored slots (weight 0).
    Returns:
      [N] float32: log w_n with logsumexp over valid slots equal to 0, and -inf on
      invalid slots.
    """
    validate_alpha(alpha)
    if _is_concrete(valid_mask) and not np.any(np.asarray(valid_mask)):
        raise ValueError("valid_mask has no valid slot: cannot build a distribution over zero states")
    if _is_concrete(log_density) and _is_concrete(valid_mask):
        ld = np.asarray(log_density)
        vm = np.asarray(valid_mask, dtype=bool)
        bad = ~np.isfinite(ld) & vm
        if bad.any():
            index = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"log_density[{index}]={float(ld[index])!r} is not finite "
                f"({int(bad.sum())} valid slots are non-finite); log-densities must be finite"
            )
    log_density = jnp.asarray(log_density, jnp.float32)
    alpha = jnp.asarray(alpha, jnp.float32)
    # jnp.where (not multiplication by the mask) so garbage in invalid slots never leaks.
    unnormalised = jnp.where(valid_mask, alpha * jnp.where(valid_mask, log_density, 0.0), -jnp.inf)
    return unnormalised - jax.nn.logsumexp(unnormalised)


def skew_cdf(log_weights: jax.Array) -> jax.Array:
    """Cumulative weights for `sample_indices`; cache it at refresh time. [N] -> [N] float32.

    Accumulated in float32; the last entry is ~1 (not exactly, rounding), which
    `sample_indices` accounts for by scaling its uniforms by `cdf[-1]`.
    """
    return jnp.cumsum(jnp.exp(log_weights.astype(jnp.float32)))


def sample_indices(rng: jax.Array, cdf: jax.Array, batch_size: int) -> jax.Array:
    """Draw `batch_size` slot indices with replacement from the weights behind `cdf`.

    O(B log N): B uniforms searched in the cached CDF. A slot of weight 0 is never
    returned (with side="right" the first index whose cumulative weight exceeds
    u·total has positive weight).

    Args:
      rng: PRNG key.
      cdf: [N] float32 from `skew_cdf`.
      batch_size: B >= 1 (static).
    Returns:
      [B] int32 indices into the N slots.
    """
    validate_batch_size(batch_size)
    total = cdf[-1]
    uniforms = jax.random.uniform(rng, (batch_size,), dtype=cdf.dtype) * total
    indices = jnp.searchsorted(cdf, uniforms, side="right")
    return jnp.minimum(indices, cdf.shape[0] - 1).astype(jnp.int32)


def skewed_sample(
    rng: jax.Array, log_density: jax.Array, alpha, valid_mask: jax.Array, batch_size: int
) -> jax.Array:
    """Convenience: weights, CDF and B indices in one call. [N] -> [B] int32."""
    return sample_indices(rng, skew_cdf(skew_log_weights(log_density, alpha, valid_mask)), batch_size)

