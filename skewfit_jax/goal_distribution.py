"""The goal distribution of Skew-Fit: which buffer slots goals come from, and the skew weights.

    SkewCache                            a run's skew state: the CDF of p_skewed cached at the
                                         last refresh [N] and whether it holds p̂^alpha weights
    goal_sampling_cdf(run, clock)        [N] CDF over buffer slots: p_skewed (cached at the last
                                         refresh) once skewed weights exist and alpha != 0,
                                         else uniform over the written slots (RIG, MLE epochs)
    exploration_goals(spec, run, ...)    the goals (latents [n, Z], observations [n, *O]) the
                                         episodes about to start pursue: the skewed buffer, the
                                         VAE prior, or the method's own (`Method.exploration_goals`,
                                         e.g. DISCERN's diverse goal buffer or the goal GAN's set);
                                         the prior while nothing is written and during the
                                         release's pre-collection
    relabel_goal_sampler(spec, run, ..)  the 50 % "sampled" relabelled goals of SAC batches
    buffer_log_densities(spec, runs)     the density pass p̂ over the buffer [A', S, N] of the
                                         alpha != 0 runs (from the last refresh's posteriors)
    skew_refresh(spec, runs)             that density pass, the weights p̂^alpha and their CDF,
                                         for the alpha != 0 runs of the grid
                                         (`skewfit_jax.skew` has the math)

`spec` is the learner's `LearnerSpec` (static settings), `run` one run's `RunState`, `runs`
the grid of runs with leading [A, S] axes (`skewfit_jax.learner`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from skewfit_jax import replay as replay_lib
from skewfit_jax import runtime, skew

Metrics = dict[str, jax.Array]


@struct.dataclass
class SkewCache:
    """One run's skew state. cdf [N] float32: the CDF of p_skewed over the buffer slots at
    the last skew refresh (zeros before the first, and always for alpha = 0, which never
    computes one); ready [] bool: the last VAE phase's refresh computed p̂^alpha weights."""

    cdf: jax.Array
    ready: jax.Array

    @classmethod
    def empty(cls, num_slots: int) -> SkewCache:
        return cls(cdf=jnp.zeros((num_slots,), jnp.float32), ready=jnp.zeros((), bool))
RunState = Any  # skewfit_jax.learner.RunState
Clock = Any  # skewfit_jax.learner.Clock
LearnerSpec = Any  # skewfit_jax.learner.LearnerSpec


def goal_sampling_cdf(run: RunState, clock: Clock, buffer: replay_lib.ReplayBuffer | None = None) -> jax.Array:
    """[N] unnormalised CDF over buffer slots used for goals and VAE batches (module doc)."""
    buffer = run.replay if buffer is None else buffer
    uniform_cdf = skew.monotone_cdf(replay_lib.written_mask(buffer).reshape(-1))
    use_skew = run.skew.ready & (run.alpha != 0.0)
    return jnp.where(use_skew, run.skew.cdf, uniform_cdf)


def buffer_goal_latents(buffer, cdf, rng, n: int) -> tuple[jax.Array, jax.Array]:
    """(latents [n, Z], slot indices [n]) of buffer slots drawn from a goal-sampling CDF [N]."""
    indices = skew.sample_indices(rng, cdf, n)
    return replay_lib.flat_latents(buffer)[indices], indices


def exploration_goals(spec: LearnerSpec, run: RunState, clock: Clock, buffer, rng, n: int):
    """(goal latents [n, Z], goal observations [n, *O]) for the episodes about to start."""
    model, config = spec.model, spec.config
    prior_key, buffer_key = jax.random.split(rng)
    prior_latents = model.sample_prior_goals(run.model, prior_key, n)
    prior_observations = model.decode_goals(run.model, prior_latents)
    if config.goal_source == "prior":
        return prior_latents, prior_observations
    if spec.method.exploration_goals is not None:
        latents, observations, available = spec.method.exploration_goals(spec, run, buffer_key, n)
        use_prior = ~available | (clock.env_steps < config.pre_collection_env_steps)
    else:
        latents, indices = buffer_goal_latents(buffer, goal_sampling_cdf(run, clock, buffer), buffer_key, n)
        if config.rollout_goal_images == "source":
            observations = replay_lib.flat_frames(buffer)[indices]
        else:
            observations = model.decode_goals(run.model, latents)
        use_prior = (replay_lib.num_written_slots(buffer) == 0) | (clock.env_steps < config.pre_collection_env_steps)
    return (jnp.where(use_prior, prior_latents, latents),
            jnp.where(use_prior, prior_observations, observations))


def relabel_goal_sampler(spec: LearnerSpec, run: RunState, clock: Clock) -> Callable[[jax.Array, int], jax.Array]:
    """(rng, n) -> [n, Z]: the 50 % "sampled" relabelled goals: the VAE prior, or the
    exploration goal source (the method's `relabel_goals`, else the goal-sampling CDF)."""
    if spec.config.relabel_goal_source == "prior" or spec.config.goal_source == "prior":
        return lambda rng, n: spec.model.sample_prior_goals(run.model, rng, n)
    if spec.method.relabel_goals is not None:
        return lambda rng, n: spec.method.relabel_goals(spec, run, rng, n)
    cdf = goal_sampling_cdf(run, clock)  # once per SAC phase, not per batch
    return lambda rng, n: buffer_goal_latents(run.replay, cdf, rng, n)[0]


SKEW_METRICS = ("skew_nonfinite_log_density", "skew_mean_log_density", "skew_effective_sample_fraction",
                "skew_valid_slots")


def _select_rows(tree, rows: tuple[int, ...]):
    """Leaves [A, ...] -> [len(rows), ...]: a static slice when rows are contiguous."""
    if rows == tuple(range(rows[0], rows[-1] + 1)):
        return jax.tree.map(lambda leaf: leaf[rows[0]:rows[-1] + 1], tree)
    index = np.asarray(rows)
    return jax.tree.map(lambda leaf: leaf[index], tree)


def skew_weights_of(log_density, valid, alpha) -> tuple[jax.Array, Metrics]:
    """One run: log p̂ [N], valid [N] -> (CDF of p̂^alpha [N], metrics of [])."""
    log_weights = skew.skew_log_weights(log_density, alpha, valid)
    weights = jnp.exp(log_weights)
    num_valid = skew.num_valid_slots(valid)
    finite_valid = valid & jnp.isfinite(log_density)
    mean_log_density = jnp.sum(jnp.where(finite_valid, log_density, 0.0)) / jnp.maximum(jnp.sum(finite_valid), 1)
    metrics = {
        "skew_nonfinite_log_density": skew.count_nonfinite(log_density, valid).astype(jnp.float32),
        "skew_mean_log_density": mean_log_density,
        "skew_effective_sample_fraction": 1.0 / (jnp.maximum(num_valid, 1) * jnp.sum(jnp.square(weights))),
        "skew_valid_slots": num_valid.astype(jnp.float32),
    }
    return skew.skew_cdf(log_weights), metrics


def buffer_log_densities(spec: LearnerSpec, runs: RunState) -> jax.Array:
    """log p̂ [A', S, N] float32 of every written slot of the alpha != 0 runs (A' =
    len(spec.skewed_rows); unwritten slots 0). The buffers are read one chunk of
    `full_buffer_chunk_size` slots at a time for all those runs together, so nothing of the
    size of a buffer is copied; every run has written the same number of slots (one shared
    schedule).

    A model with a posterior (`ObservationModel.posterior_log_density`, the conv VAE) takes
    each slot's q(z|x) from the last latent refresh (`replay.latents`, `latent_log_vars`),
    so the encoder does not run again, and slot n's K latents come from fold_in(key, n): the
    result does not depend on the chunk size. Other models (the states' MLP VAE, whose
    encoder is not the policy's) run `log_density` on each chunk with the key fold_in(key,
    chunk start). key: fold_in(run.rng, 2) of each run."""
    rows = spec.skewed_rows
    model = spec.model
    num_alphas, num_seeds = runs.alpha.shape
    frames = runs.replay.frames  # [A, S, C, E, *O]
    flat = frames.reshape((num_alphas, num_seeds, -1) + frames.shape[4:])  # [A, S, N, *O]
    num_slots = flat.shape[2]
    size = min(spec.config.full_buffer_chunk_size, num_slots)
    capacity_per_env, num_envs = frames.shape[2], frames.shape[3]
    num_written = (jnp.minimum(runs.replay.steps_written[0, 0], capacity_per_env) * num_envs).astype(jnp.int32)
    num_chunks = (num_written + size - 1) // size
    skewed_models = _select_rows(runs.model, rows)
    density_keys = jax.vmap(jax.vmap(lambda key: jax.random.fold_in(key, 2)))(_select_rows(runs.rng, rows))
    posterior = None
    if model.posterior_log_density is not None:
        posterior = tuple(leaf.reshape((len(rows), num_seeds, num_slots, leaf.shape[-1]))
                          for leaf in _select_rows((runs.replay.latents, runs.replay.latent_log_vars), rows))

    def chunk_values(start):  # [A', S, c]
        chunk = _select_rows(jax.lax.dynamic_slice_in_dim(flat, start, size, axis=2), rows)  # [A', S, c, *O]
        if posterior is None:
            return jax.vmap(jax.vmap(lambda m, f, k: model.log_density(m, f, jax.random.fold_in(k, start))))(
                skewed_models, chunk, density_keys)
        means, log_vars = (jax.lax.dynamic_slice_in_dim(leaf, start, size, axis=2) for leaf in posterior)
        indices = start + jnp.arange(size, dtype=jnp.int32)
        return jax.vmap(jax.vmap(lambda m, f, mean, log_var, k: model.posterior_log_density(
            m, f, mean, log_var, indices, k)))(skewed_models, chunk, means, log_vars, density_keys)

    def one_chunk(index, log_density):  # log_density [A', S, N]
        start = jnp.minimum(index * size, num_slots - size).astype(jnp.int32)
        values = chunk_values(start)
        written = (start + jnp.arange(size)) < num_written
        values = jnp.where(written, values, jax.lax.dynamic_slice_in_dim(log_density, start, size, axis=2))
        return jax.lax.dynamic_update_slice_in_dim(log_density, values.astype(jnp.float32), start, axis=2)

    return jax.lax.fori_loop(0, num_chunks, one_chunk, jnp.zeros((len(rows), num_seeds, num_slots), jnp.float32))


def skew_refresh(spec: LearnerSpec, runs: RunState) -> tuple[RunState, Metrics]:
    """The density pass (`buffer_log_densities`) and p̂^alpha weights of every run with
    alpha != 0 (grid level: runs [A, S]). Metrics [A, S], NaN on the alpha = 0 rows."""
    rows = spec.skewed_rows
    num_alphas, num_seeds = runs.alpha.shape
    nan_metrics = {name: jnp.full((num_alphas, num_seeds), jnp.nan, jnp.float32) for name in SKEW_METRICS}
    if not rows:
        return runs, nan_metrics
    with runtime.matmul_precision_scope(spec.config.refresh_matmul_precision):
        log_density = buffer_log_densities(spec, runs)
    valid = jax.vmap(jax.vmap(replay_lib.skew_valid_mask))(_select_rows(runs.replay, rows))
    cdfs, metrics = jax.vmap(jax.vmap(skew_weights_of))(log_density, valid, _select_rows(runs.alpha, rows))
    index = np.asarray(rows)
    runs = runs.replace(skew=runs.skew.replace(cdf=runs.skew.cdf.at[index].set(cdfs)))
    return runs, {name: nan_metrics[name].at[index].set(metrics[name]) for name in SKEW_METRICS}
