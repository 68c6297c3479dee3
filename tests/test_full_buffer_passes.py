"""The passes over the whole replay buffer (issue 62): the latent refresh's encoder pass feeds
the density pass, and the chunk size they run in changes nothing but float rounding.

A tiny conv VAE (latent 4, K = 2 importance samples) and hand-made runs ([A, S] = [2, 2],
alpha -1 and 0; buffers of 2 envs × 20 rows, 13 rows written, random uint8 frames), no env:
`learner.refresh_run_latents` then `goal_distribution.buffer_log_densities`, against
`vae_conv.image_log_density` (the two-pass path: it encodes every image itself) with the
same keys.

Tolerances (float32 on CPU; the paths differ only in the batch the encoder runs on):
latents and log-variances within 1e-5 absolute; log p̂ (about -9.9e3 nats for random
frames) within 1e-6 relative (≈ 0.01 nats), far below the 0.5 nats that moving every
posterior mean by 2 changes it.
"""

from __future__ import annotations

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skewfit_jax import learner_config as lc
from skewfit_jax import observation_models, replay, vae_conv
from skewfit_jax.goal_distribution import SkewCache, buffer_log_densities, skew_refresh
from skewfit_jax.learner.carry import LearnerSpec, RunState
from skewfit_jax.learner.iteration import refresh_run_latents, train_vae

LATENT_DIM, NUM_SAMPLES = 4, 2
ALPHAS, NUM_SEEDS = (-1.0, 0.0), 2
NUM_ENVS, ROWS, ROWS_WRITTEN = 2, 20, 13
WRITTEN = NUM_ENVS * ROWS_WRITTEN  # 26 of N = 40 slots
LATENT_ATOL, LOG_DENSITY_RTOL = 1e-5, 1e-6

VAE_CONFIG = vae_conv.ConvVAEConfig(latent_dim=LATENT_DIM)
VAE = vae_conv.make_conv_vae(VAE_CONFIG)
image_log_density = jax.jit(VAE.image_log_density, static_argnums=3, static_argnames="chunk_size")
posterior_log_density = jax.jit(VAE.posterior_log_density, static_argnums=6)


@functools.cache
def spec_with(chunk_size: int) -> LearnerSpec:
    config = lc.LearnerConfig(
        num_envs=NUM_ENVS, episode_length=3, episodes_per_iteration=1, replay_capacity=NUM_ENVS * ROWS,
        sac_batch_size=8, sac_updates_per_env_step=1, sac_updates_per_block=6, vae_batch_size=4,
        vae_schedule=lc.VAESchedule(epoch_env_steps=6, mle_epochs=1, mle_batches=2, skew_batches=2),
        num_eval_envs=2, full_buffer_chunk_size=chunk_size)
    model = observation_models.make_conv_observation_model(VAE_CONFIG, num_latent_samples=NUM_SAMPLES)
    replay_config = config.replay_config(2, LATENT_DIM, vae_conv.IMAGE_SHAPE, jnp.uint8)
    return LearnerSpec(config=config, env=None, model=model, sac_config=None, replay_config=replay_config,
                       eval_goals=None, eval_goal_sampler=None, skewed_rows=(0,), buffer_metrics=None)


def one_run(key, alpha, spec: LearnerSpec) -> RunState:
    frames_key, model_key, run_key = jax.random.split(key, 3)
    buffer = replay.init_replay_buffer(spec.replay_config)
    frames = jax.random.randint(frames_key, buffer.frames.shape, 0, 256).astype(jnp.uint8)
    buffer = buffer.replace(frames=frames, steps_written=jnp.asarray(ROWS_WRITTEN, jnp.int32))
    model = spec.model.init(model_key)
    return RunState(rng=run_key, alpha=jnp.asarray(alpha, jnp.float32), env_state=None, eval_env_state=None,
                    replay=buffer, skew=SkewCache.empty(buffer.frames.shape[0] * NUM_ENVS), model=model, sac=None)


@functools.cache
def grid(spec: LearnerSpec) -> RunState:
    """[A, S] runs, each with its own frames, VAE and key (one compiled program)."""
    keys = jax.random.split(jax.random.PRNGKey(0), len(ALPHAS) * NUM_SEEDS).reshape(len(ALPHAS), NUM_SEEDS, -1)
    alphas = jnp.broadcast_to(jnp.asarray(ALPHAS, jnp.float32)[:, None], (len(ALPHAS), NUM_SEEDS))
    return jax.jit(jax.vmap(jax.vmap(lambda key, alpha: one_run(key, alpha, spec))))(keys, alphas)


@functools.cache
def refreshed(chunk_size: int) -> RunState:
    """The grid after the latent refresh in chunks of chunk_size (each compiled once)."""
    spec = spec_with(chunk_size)
    return jax.jit(jax.vmap(jax.vmap(lambda run: refresh_run_latents(spec, run))))(grid(spec))


@functools.cache
def density_pass(chunk_size: int):
    """runs -> log p̂ [A' = 1, S, N] in chunks of chunk_size (jitted once)."""
    spec = spec_with(chunk_size)
    return jax.jit(lambda runs: buffer_log_densities(spec, runs))


def two_pass_log_density(run: RunState) -> np.ndarray:
    """[WRITTEN]: the density of the written slots with its own encoder pass, the same keys."""
    frames = replay.flat_frames(run.replay)[:WRITTEN]
    return np.asarray(image_log_density(run.model.params, frames, jax.random.fold_in(run.rng, 2), NUM_SAMPLES,
                                        chunk_size=None))


def run_at(runs: RunState, a: int, s: int) -> RunState:
    return jax.tree.map(lambda leaf: leaf[a, s], runs)


def test_the_density_pass_takes_the_refresh_posterior_and_equals_the_two_pass_density():
    runs = refreshed(3)
    for s in range(NUM_SEEDS):  # the refresh stored the encoder's posterior of every written slot
        run = run_at(runs, 0, s)
        mean, log_var = VAE.encode(run.model.params, replay.flat_frames(run.replay)[:WRITTEN])
        np.testing.assert_allclose(replay.flat_latents(run.replay)[:WRITTEN], mean, atol=LATENT_ATOL)
        np.testing.assert_allclose(replay.flat_latent_log_vars(run.replay)[:WRITTEN], log_var, atol=LATENT_ATOL)
    shared = np.asarray(density_pass(3)(runs))  # [A' = 1, S, N]
    assert shared.shape == (1, NUM_SEEDS, NUM_ENVS * ROWS)
    for s in range(NUM_SEEDS):
        np.testing.assert_allclose(shared[0, s, :WRITTEN], two_pass_log_density(run_at(runs, 0, s)),
                                   rtol=LOG_DENSITY_RTOL)
        np.testing.assert_array_equal(shared[0, s, WRITTEN:], 0.0)  # unwritten slots are not scored

    # It reads the stored posterior: move every mean by 2 and the density moves with it, to what
    # the density of those posteriors is.
    moved = runs.replace(replay=runs.replay.replace(latents=runs.replay.latents + 2.0))
    moved_density = np.asarray(density_pass(3)(moved))
    for s in range(NUM_SEEDS):
        run = run_at(moved, 0, s)
        assert np.all(np.abs(moved_density[0, s, :WRITTEN] - shared[0, s, :WRITTEN]) > 0.5)
        expected = posterior_log_density(
            run.model.params, replay.flat_frames(run.replay)[:WRITTEN], replay.flat_latents(run.replay)[:WRITTEN],
            replay.flat_latent_log_vars(run.replay)[:WRITTEN], jnp.arange(WRITTEN), jax.random.fold_in(run.rng, 2),
            NUM_SAMPLES)
        np.testing.assert_allclose(moved_density[0, s, :WRITTEN], expected, rtol=LOG_DENSITY_RTOL)


def test_the_chunk_size_of_the_refresh_and_the_density_pass_changes_nothing_but_rounding():
    """Chunks of 3 (9 chunks over the 26 written slots, the last one partly unwritten)
    against one chunk of all 40 slots: the same latents, log-variances and log-densities."""
    reference, runs = refreshed(64), refreshed(3)
    written = np.asarray(replay.written_mask(run_at(runs, 0, 0).replay)).reshape(-1)
    for name in ("latents", "latent_log_vars"):
        values = np.asarray(getattr(runs.replay, name)).reshape(len(ALPHAS), NUM_SEEDS, -1, LATENT_DIM)
        expected = np.asarray(getattr(reference.replay, name)).reshape(values.shape)
        np.testing.assert_allclose(values[:, :, written], expected[:, :, written], atol=LATENT_ATOL, err_msg=name)
    np.testing.assert_allclose(np.asarray(runs.replay.goal_latents), np.asarray(reference.replay.goal_latents),
                               atol=LATENT_ATOL)
    density, reference_density = density_pass(3)(runs), density_pass(64)(reference)
    np.testing.assert_allclose(np.asarray(density), np.asarray(reference_density), rtol=LOG_DENSITY_RTOL)


def test_the_chunk_size_is_validated():
    with pytest.raises(ValueError, match="full_buffer_chunk_size=0"):
        dataclasses.replace(spec_with(3).config, full_buffer_chunk_size=0)


# ----------------------------------------------------------------------------- the VAE phase's settings


def spec_changed(model_changes: dict | None = None, **config_changes) -> LearnerSpec:
    spec = spec_with(3)
    model = spec.model
    if model_changes:
        model = observation_models.make_conv_observation_model(dataclasses.replace(VAE_CONFIG, **model_changes),
                                                               num_latent_samples=NUM_SAMPLES)
    return spec._replace(config=dataclasses.replace(spec.config, **config_changes), model=model)


@functools.cache
def trained(unroll: int = 1, flat: bool = False, num_batches: int = 4):
    """The first run after `num_batches` batches of `train_vae` (and its refresh), with
    vae_loop_unroll=unroll and Adam over a flat vector or not; and its metrics."""
    spec = spec_changed(dict(flat_optimizer_state=flat) if flat else None, vae_loop_unroll=unroll)
    run = run_at(grid(spec), 0, 0)
    return jax.jit(lambda r: train_vae(spec, r, None, jax.random.PRNGKey(5), jnp.asarray(num_batches)))(run)


@pytest.mark.parametrize("changes", [dict(unroll=2), dict(flat=True)], ids=["unroll_2", "flat_adam"])
def test_the_vae_loop_unrolled_or_on_a_flat_adam_state_trains_the_same_vae(changes):
    """4 batches: 2 loop iterations of 2, or Adam over one raveled vector: the same parameters
    (1e-5 relative, 1e-7 absolute: float rounding) and the same batch count."""
    reference, reference_metrics = trained()
    result, metrics = trained(**changes)
    assert float(metrics["vae_batches"]) == float(reference_metrics["vae_batches"]) == 4.0
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
                 result.model.params, reference.model.params)
    assert not np.allclose(jax.tree.leaves(result.model.params)[0], jax.tree.leaves(run_at(grid(spec_with(3)), 0, 0)
                                                                                   .model.params)[0])  # it trained


def _equations(jaxpr):
    """Every equation of a closed jaxpr and of the jaxprs nested in it (loop bodies, jit calls)."""
    for eqn in jaxpr.jaxpr.eqns if hasattr(jaxpr, "jaxpr") else jaxpr.eqns:
        yield eqn
        for inner in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from _equations(inner)


def test_the_vae_loops_body_holds_vae_loop_unroll_training_steps():
    """vae_loop_unroll=2: the fori_loop's body calls the model's training step twice (1 by default)."""
    def steps_in_loop_body(unroll):
        spec = spec_changed(vae_loop_unroll=unroll)
        jaxpr = jax.make_jaxpr(lambda r: train_vae(spec, r, None, jax.random.PRNGKey(5), jnp.asarray(4)))(
            run_at(grid(spec_with(3)), 0, 0))
        counts = [sum(eqn.primitive.name in ("pjit", "jit") and eqn.params["name"] == "train_step"
                      for eqn in _equations(loop.params["body_jaxpr"]))
                  for loop in _equations(jaxpr) if loop.primitive.name == "while"]
        assert sum(count > 0 for count in counts) == 1, counts  # one loop trains: the VAE's
        return max(counts)

    assert (steps_in_loop_body(1), steps_in_loop_body(2)) == (1, 2)


def test_a_flat_adam_state_holds_one_vector_per_moment():
    """flat_optimizer_state=True: Adam's moments are two [P] vectors (P: the VAE's parameter
    count) and its step count, not trees shaped like the parameters."""
    result, _ = trained(flat=True)
    size = sum(leaf.size for leaf in jax.tree.leaves(result.model.params))
    shapes = sorted(leaf.shape for leaf in jax.tree.leaves(result.model.opt_state))
    assert shapes == [(), (size,), (size,)], shapes


def test_density_dtype_reaches_the_learners_density_pass():
    """density_dtype="bfloat16": every matrix product and convolution of the learner's density
    pass (`buffer_log_densities`, through the model's posterior_log_density) takes bfloat16
    operands; float32 by default."""
    def operand_dtypes(spec):
        jaxpr = jax.make_jaxpr(lambda runs: buffer_log_densities(spec, runs))(refreshed(3))
        return {str(eqn.invars[0].aval.dtype) for eqn in _equations(jaxpr)
                if eqn.primitive.name in ("dot_general", "conv_general_dilated")}

    spec = spec_with(3)
    reduced = spec._replace(model=observation_models.make_conv_observation_model(
        VAE_CONFIG, num_latent_samples=NUM_SAMPLES, density_dtype="bfloat16"))
    assert operand_dtypes(spec) == {"float32"}
    assert operand_dtypes(reduced) == {"bfloat16"}


def test_the_vae_loop_unroll_must_divide_the_schedules_batch_counts():
    with pytest.raises(ValueError, match=r"vae_loop_unroll=3 must divide vae_schedule.mle_batches=2"):
        dataclasses.replace(spec_with(3).config, vae_loop_unroll=3)


DOT = re.compile(r"stablehlo\.dot_general .*?precision = \[(\w+), \w+\].*?loc\((#loc\d+)\)")
LOCATION = re.compile(r"^(#loc\d+) = loc\(\"([^\"]*)\"", re.M)


def dot_precisions(text: str) -> tuple[set, set]:
    """(precisions of the differentiated dots, those of the others) in a StableHLO text lowered
    with debug info: in `train_vae` the VAE's training steps are the only code under a
    gradient (op names "jvp(...)", "transpose(jvp(...))"), the refresh's encoder is not."""
    names = dict(LOCATION.findall(text))
    found = DOT.findall(text)
    assert len(found) == text.count("stablehlo.dot_general") > 0
    differentiated, others = set(), set()
    for precision, location in found:
        (differentiated if "jvp(" in names[location] else others).add(precision)
    return differentiated, others


def test_each_phase_precision_reaches_the_matrix_products_of_its_phase_only():
    """Under a process precision of "highest": vae_matmul_precision="tensorfloat32" makes every
    dot of the VAE's training steps HIGH and none else, refresh_matmul_precision="default"
    every dot of the refresh (in train_vae) and of the density pass DEFAULT; None keeps HIGHEST.
    (A CPU computes float32 whatever they say; this checks what XLA is asked.)"""
    spec = spec_changed(vae_matmul_precision="tensorfloat32", refresh_matmul_precision="default")
    run = run_at(grid(spec), 0, 0)
    with jax.default_matmul_precision("highest"):
        text = jax.jit(lambda r: train_vae(spec, r, None, jax.random.PRNGKey(5), jnp.asarray(2))).lower(
            run).as_text(debug_info=True)
        assert dot_precisions(text) == ({"HIGH"}, {"DEFAULT"})
        density = jax.jit(lambda runs: skew_refresh(spec, runs)).lower(grid(spec)).as_text(debug_info=True)
        assert dot_precisions(density) == (set(), {"DEFAULT"})
        default_spec = spec_changed()
        text = jax.jit(lambda r: train_vae(default_spec, r, None, jax.random.PRNGKey(5), jnp.asarray(2))).lower(
            run).as_text(debug_info=True)
        assert dot_precisions(text) == ({"HIGHEST"}, {"HIGHEST"})
    with pytest.raises(ValueError, match="refresh_matmul_precision='tf32'"):
        spec_changed(refresh_matmul_precision="tf32")
