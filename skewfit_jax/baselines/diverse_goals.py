"""DISCERN's goal proposal (Warde-Farley et al. 2019): a fixed-size buffer of past latents kept diverse.

    entries  M latents (and the observations they encode, re-encoded at every latent refresh)
    filling  while fewer than M are held, every candidate is appended
    full     each candidate is considered with probability p_replace; then a uniformly drawn
             incumbent i is replaced when the candidate c is farther from the other entries,
                 Σ_{j≠i} ‖c − l_j‖ > Σ_{j≠i} ‖l_i − l_j‖,
             or, failing that, with probability p_add_non_diverse
    goals    uniform over the held entries (exploration goals, and the relabelled goals where
             relabel_goal_source="exploration", as experiments/runner/methods.py chooses)

This is the rule the authors' Skew-Fit export codes (jcoreyes/erl,
`rlkit/torch/vae/discern_diverse_algorithm.py`, class DiverseGoals, which nothing in that
export constructs), with two slips fixed: it measures the incumbent from `goal_dist - cur_goal`
instead of its own latent, and it replaces when `random() > p_add_non_diverse`, i.e. 95 % of
the time. The DISCERN paper's own wording of the rule was not checked here; the Skew-Fit
paper's E.1 calls DISCERN's goal sampling "a non-parametric approach based on clustering",
and no clustering is done here. With p_add_non_diverse = 0 the summed pairwise distance of
the entries never decreases (tests/test_baselines.py): a replacement changes it by exactly the
difference of the two sums above.

Candidates are the frames an iteration's rollout wrote, in the order written. Shapes: M
entries, Z latent dim, *O observation shape, n candidates.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from skewfit_jax._validate import check_float, check_int
from skewfit_jax.method import Method


@dataclasses.dataclass(frozen=True)
class GoalBufferConfig:
    """size M (1024), p_replace (0.01) and p_add_non_diverse (0.05): the values of the authors'
    DISCERN config (jcoreyes/erl, experiments/references/discern/door.py, p_replace from its
    sweep), which nothing in that export reads."""

    size: int = 1024
    p_replace: float = 0.01
    p_add_non_diverse: float = 0.05

    def __post_init__(self):
        check_int("GoalBufferConfig", "size", self.size, low=2)
        check_float("GoalBufferConfig", "p_replace", self.p_replace, 0.0, 1.0)
        check_float("GoalBufferConfig", "p_add_non_diverse", self.p_add_non_diverse, 0.0, 1.0)


@struct.dataclass
class DiverseGoalBuffer:
    latents: jax.Array  # [M, Z] float32
    observations: jax.Array  # [M, *O]
    count: jax.Array  # [] int32, entries held (the first `count` rows)


def init_goal_buffer(size: int, latent_dim: int, observation_shape, observation_dtype) -> DiverseGoalBuffer:
    return DiverseGoalBuffer(latents=jnp.zeros((size, latent_dim), jnp.float32),
                             observations=jnp.zeros((size,) + tuple(observation_shape), observation_dtype),
                             count=jnp.zeros((), jnp.int32))


def summed_distances(latents: jax.Array, held: jax.Array, point: jax.Array, excluded: jax.Array) -> jax.Array:
    """Σ ‖point − l_j‖ over the held entries j other than `excluded` (an index) []."""
    distances = jnp.linalg.norm(latents - point, axis=-1)
    others = held & (jnp.arange(latents.shape[0]) != excluded)
    return jnp.sum(jnp.where(others, distances, 0.0))


def total_pairwise_distance(buffer: DiverseGoalBuffer) -> jax.Array:
    """Σ_{i<j} ‖l_i − l_j‖ over the held entries []."""
    held = jnp.arange(buffer.latents.shape[0]) < buffer.count
    distances = jnp.linalg.norm(buffer.latents[:, None] - buffer.latents[None], axis=-1)
    return 0.5 * jnp.sum(jnp.where(held[:, None] & held[None], distances, 0.0))


def consider(buffer: DiverseGoalBuffer, latent, observation, rng, config: GoalBufferConfig) -> DiverseGoalBuffer:
    """One candidate (latent [Z], observation [*O]) through the rule of the module docstring."""
    size = buffer.latents.shape[0]
    consider_key, incumbent_key, anyway_key = jax.random.split(rng, 3)
    held = jnp.arange(size) < buffer.count
    incumbent = jax.random.randint(incumbent_key, (), 0, size)
    farther = (summed_distances(buffer.latents, held, latent, incumbent)
               > summed_distances(buffer.latents, held, buffer.latents[incumbent], incumbent))
    anyway = jax.random.uniform(anyway_key) < config.p_add_non_diverse
    replace = (jax.random.uniform(consider_key) < config.p_replace) & (farther | anyway)
    full = buffer.count >= size
    slot = jnp.where(full, incumbent, buffer.count)
    write = ~full | replace
    return DiverseGoalBuffer(
        latents=buffer.latents.at[slot].set(jnp.where(write, latent, buffer.latents[slot])),
        observations=buffer.observations.at[slot].set(jnp.where(write, observation, buffer.observations[slot])),
        count=jnp.minimum(buffer.count + 1, size))


def consider_all(buffer: DiverseGoalBuffer, latents, observations, rng, config: GoalBufferConfig) -> DiverseGoalBuffer:
    """Candidates latents [n, Z], observations [n, *O], one after another."""
    def step(current, inputs):
        return consider(current, *inputs, config), None

    buffer, _ = jax.lax.scan(step, buffer, (latents, observations, jax.random.split(rng, latents.shape[0])))
    return buffer


def sample_goals(buffer: DiverseGoalBuffer, rng, n: int) -> tuple[jax.Array, jax.Array]:
    """(latents [n, Z], observations [n, *O]) uniform over the held entries (entry 0 when empty)."""
    indices = jax.random.randint(rng, (n,), 0, jnp.maximum(buffer.count, 1))
    return buffer.latents[indices], buffer.observations[indices]


def refresh(buffer: DiverseGoalBuffer, encode_fn) -> DiverseGoalBuffer:
    """The entries' latents re-encoded from their observations (encode_fn: [M, *O] -> [M, Z])."""
    return buffer.replace(latents=encode_fn(buffer.observations).astype(jnp.float32))


# ----------------------------------------------------------------------------- the method (`skewfit_jax.method`)


def init_state(spec, model_state, rng) -> dict:
    """{"goal_buffer": an empty DiverseGoalBuffer}."""
    return {"goal_buffer": init_goal_buffer(spec.config.goal_buffer.size, spec.model.latent_dim,
                                            spec.model.observation_shape, spec.model.observation_dtype)}


def held_goals(spec, run, rng, n: int):
    """(latents [n, Z], observations [n, *O], available []): uniform over the held entries,
    not available while the buffer is empty."""
    buffer = run.baseline["goal_buffer"]
    latents, observations = sample_goals(buffer, rng, n)
    return latents, observations, buffer.count > 0


def relabel_goals(spec, run, rng, n: int) -> jax.Array:
    return held_goals(spec, run, rng, n)[0]


def iteration_frames(spec, buffer):
    """(latents [n, Z], observations [n, *O]) of the frames the iteration's rollout wrote to
    the replay buffer, in the order written (n = episodes_per_iteration · (H + 1) · E)."""
    config = spec.config
    steps = config.episodes_per_iteration * (config.episode_length + 1)
    rows = (buffer.steps_written - steps + jnp.arange(steps)) % buffer.capacity_per_env
    latents = buffer.latents[rows].reshape(-1, buffer.latents.shape[-1])
    return latents, buffer.frames[rows].reshape((-1,) + buffer.frames.shape[2:])


def after_rollout(spec, run, clock, rng):
    """The goal buffer considers the rollout's frames; metrics `goals_held`,
    `goals_mean_pairwise_distance`."""
    latents, observations = iteration_frames(spec, run.replay)
    buffer = consider_all(run.baseline["goal_buffer"], latents, observations, rng, spec.config.goal_buffer)
    held = jnp.maximum(buffer.count, 2).astype(jnp.float32)
    metrics = {"goals_held": buffer.count.astype(jnp.float32),
               "goals_mean_pairwise_distance": total_pairwise_distance(buffer) / (held * (held - 1) / 2)}
    return run.replace(baseline={**run.baseline, "goal_buffer": buffer}), metrics


def refresh_latents(spec, run, encode):
    return run.replace(baseline={**run.baseline, "goal_buffer": refresh(run.baseline["goal_buffer"], encode)})


METHOD = Method(name="diverse_buffer", init_state=init_state, exploration_goals=held_goals,
                relabel_goals=relabel_goals, after_rollout=after_rollout,
                refresh_latents=refresh_latents)  # LearnerConfig(goal_source="diverse_buffer")
