"""AutoGoal GAN (Florensa et al. 2018): a least-squares GAN of goals "of intermediate difficulty".

A run holds a goal set of `gan_goals` generated + `replayed_goals` old goals (2 : 1, as in the
original's 200 + 100). Exploration episodes take the set's goals WITHOUT replacement, in a
random order drawn with the set and cycled (`episode_goal_ids`; the original's
UniformListStateGenerator(with_replacement=False) draws without replacement until its list is
used up), so every goal of the set is pursued equally often. An episode succeeds when its
latent comes within success_threshold of the goal at ANY of its steps 1 … H (the original:
its goal env sets `goal_reached` = distance < terminal_eps at each step, ends the episode
there (terminate_env=True), and labels with the path's sum of `goal_reached`, i.e. 1 if reached
at any step) or, with success_at="final_step", at its last step only. Every
`iterations_per_goal_set` iterations (the original's 5 policy iterations per outer iteration)
a label round:

    labelled       goals pursued in at least `min_attempts` episodes (the original's
                   label_states_from_paths keeps only goals with >= n_traj = 2 paths);
                   the others take no part in the round
    label y_g = 1  exactly when  R_min ≤ R_g ≤ R_max   (R_g: the goal's success rate)
    discriminator  min E_labelled[y (D − b)² + (1 − y)(D − a)²] + E_noise[(D(G(n)) − a)²]
    generator      min E_noise[(D(G(n)) − c)²],        a = −1, b = 1, c = 0 (the paper)
    old goals      the good goals at least `old_goal_min_distance` from every old goal join them
    new set        G(noise) + jitter and old goals drawn uniformly (GAN goals while there are
                   none); their observations are the decoded images. The jitter is
                   N(0, σ² I_Z) with σ = goal_noise_norm / √Z, so its RMS norm is
                   goal_noise_norm whatever the latent dimension

Only episodes that pursued the set's goals count: the release's pre-collection explores
towards prior goals, and its episodes are credited to no goal (`record_episodes` takes a mask).
`goal_set_sizes` sizes the set from the episodes it gets (LearnerConfig checks that every goal
can have min_attempts of them).

The first set is drawn from the VAE prior (the original pretrains its GAN on 10,000 states
its initial policy visits). Latents change coordinates when the VAE retrains: the set's and
the old goals' latents are re-encoded from their (decoded) observations at every latent
refresh.

Shapes: G goal-set size, M old-goal capacity, Z latent dim, *O observation shape, n noise dim,
E episodes (envs) at a time, H episode length.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from skewfit_jax._validate import check_choice, check_float, check_int
from skewfit_jax.method import Method, Round, stream_key

LSGAN_A, LSGAN_B, LSGAN_C = -1.0, 1.0, 0.0  # the paper's labels for fake, real and the generator's target
SUCCESS_AT: tuple[str, ...] = ("any_step", "final_step")


@dataclasses.dataclass(frozen=True)
class GoalGANConfig:
    """Where each value comes from (the original code: florensacc/rllab-curriculum, its maze
    and ant-maze goal experiments):
    gan_goals, replayed_goals   16 and 8 by default (LearnerConfig's default 50 episodes a set,
                                2 each); a run sizes them from the episodes a set gets
                                (`goal_set_sizes`, experiments/runner/methods.py): the
                                original's 200 + 100 (2 : 1), as many as min_attempts
                                episodes each allow
    min_attempts                2, the original's n_traj (label_states_from_paths keeps goals
                                with at least n_traj paths)
    r_min, r_max                0.1 and 0.9, the paper (inclusive). The original's maze code
                                labels with label_states_from_paths' own defaults 0 and 1,
                                strictly: 0 < R < 1; with 2-9 attempts the two agree
    success_threshold           1.0 in latent units, chosen here (the original's terminal_eps:
                                0.3 m in its point maze, 1 m in its ant maze)
    success_at                  "any_step" (the original, module docstring) or "final_step"
    iterations_per_goal_set     5, the original's policy iterations per outer iteration
    gan_steps                   250, the original's ant tasks (300 for its point maze)
    goal_noise_norm             0.71, the RMS norm of the jitter added to generated goals,
                                in latent units: the original's goal_noise_level 0.5 per
                                coordinate of its 2-D goal space (RMS norm 0.5·√2 = 0.71)
                                against the ant maze's terminal_eps 1, kept relative to
                                success_threshold 1 (0.5 per latent dimension would be a
                                norm of 2 in 16 dimensions)
    noise_dim, hidden sizes     4; generator 256-256 ReLU, discriminator 128-128 leaky ReLU (0.1),
                                the original (its generator's tanh output, scaled to the goal
                                space's range, is left out: latents have no range)
    learning_rate               1e-3 with RMSProp, the original
    old_goal_capacity           1024, chosen here (the original's list has no cap)
    old_goal_min_distance       0.3 in latent units: the original's coll_eps 0.3 against its
                                ant maze's terminal_eps 1, kept relative to success_threshold 1
    """

    gan_goals: int = 16
    replayed_goals: int = 8
    min_attempts: int = 2
    r_min: float = 0.1
    r_max: float = 0.9
    success_threshold: float = 1.0
    success_at: str = "any_step"
    iterations_per_goal_set: int = 5
    gan_steps: int = 250
    goal_noise_norm: float = 0.71
    noise_dim: int = 4
    generator_hidden: int = 256
    discriminator_hidden: int = 128
    learning_rate: float = 1e-3
    old_goal_capacity: int = 1024
    old_goal_min_distance: float = 0.3

    def __post_init__(self):
        owner = "GoalGANConfig"
        for name in ("gan_goals", "replayed_goals", "min_attempts", "iterations_per_goal_set", "gan_steps",
                     "noise_dim", "generator_hidden", "discriminator_hidden", "old_goal_capacity"):
            check_int(owner, name, getattr(self, name))
        check_float(owner, "r_min", self.r_min, 0.0, 1.0)
        check_float(owner, "r_max", self.r_max, self.r_min, 1.0)
        check_choice(owner, "success_at", self.success_at, SUCCESS_AT)
        for name in ("success_threshold", "learning_rate"):
            check_float(owner, name, getattr(self, name), 0.0, low_open=True)
        for name in ("goal_noise_norm", "old_goal_min_distance"):
            check_float(owner, name, getattr(self, name), 0.0)

    @property
    def goal_set_size(self) -> int:
        return self.gan_goals + self.replayed_goals


def goal_set_sizes(episodes_per_set: int, min_attempts: int) -> tuple[int, int]:
    """(gan_goals, replayed_goals): as many goals as `episodes_per_set` episodes can each give
    `min_attempts` (G = episodes_per_set // min_attempts), split 2 : 1 like the original's
    200 + 100 (gan_goals = round(2G / 3)). Needs G >= 2."""
    check_int("goal_set_sizes", "min_attempts", min_attempts)
    size = episodes_per_set // min_attempts if isinstance(episodes_per_set, int) else 0
    if size < 2:
        raise ValueError(f"goal_set_sizes: episodes_per_set={episodes_per_set!r} must be an int >= "
                         f"{2 * min_attempts} (2 goals × min_attempts={min_attempts})")
    gan = min(size - 1, max(1, int(math.floor(2 * size / 3 + 0.5))))
    return gan, size - gan


class MLP(nn.Module):
    """Two hidden layers of `hidden` units (ReLU, or leaky ReLU of slope 0.1), a linear output."""

    hidden: int
    out: int
    leaky: bool = False

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.Dense(self.hidden)(x)
            x = nn.leaky_relu(x, 0.1) if self.leaky else nn.relu(x)
        return nn.Dense(self.out)(x)


@struct.dataclass
class GoalGANState:
    generator: Any  # params
    discriminator: Any
    generator_opt: Any
    discriminator_opt: Any
    goals: jax.Array  # [G, Z] the goal set's latents
    goal_observations: jax.Array  # [G, *O]
    order: jax.Array  # [G] int32, a permutation of the set: the order episodes take its goals in
    drawn: jax.Array  # [] int32, episodes that took a goal from the set since it was drawn
    attempts: jax.Array  # [G] float32 episodes that pursued each goal since the set was drawn
    successes: jax.Array  # [G] float32
    old_goals: jax.Array  # [M, Z]
    old_observations: jax.Array  # [M, *O]
    old_count: jax.Array  # [] int32


def _networks(config: GoalGANConfig, latent_dim: int):
    return MLP(config.generator_hidden, latent_dim), MLP(config.discriminator_hidden, 1, leaky=True)


def init_goal_gan(rng, config: GoalGANConfig, goals, goal_observations) -> GoalGANState:
    """A fresh GAN and the first goal set (goals [G, Z], goal_observations [G, *O]: the caller's
    source, the VAE prior)."""
    latent_dim = goals.shape[-1]
    generator_net, discriminator_net = _networks(config, latent_dim)
    generator_key, discriminator_key, order_key = jax.random.split(rng, 3)
    generator = generator_net.init(generator_key, jnp.zeros((1, config.noise_dim)))
    discriminator = discriminator_net.init(discriminator_key, jnp.zeros((1, latent_dim)))
    optimizer = optax.rmsprop(config.learning_rate)
    size = config.goal_set_size
    return GoalGANState(
        generator=generator, discriminator=discriminator, generator_opt=optimizer.init(generator),
        discriminator_opt=optimizer.init(discriminator), goals=goals.astype(jnp.float32),
        goal_observations=goal_observations, order=jax.random.permutation(order_key, size).astype(jnp.int32),
        drawn=jnp.zeros((), jnp.int32), attempts=jnp.zeros((size,), jnp.float32),
        successes=jnp.zeros((size,), jnp.float32),
        old_goals=jnp.zeros((config.old_goal_capacity, latent_dim), jnp.float32),
        old_observations=jnp.zeros((config.old_goal_capacity,) + goal_observations.shape[1:], goal_observations.dtype),
        old_count=jnp.zeros((), jnp.int32))


def intermediate_difficulty_labels(attempts, successes, r_min: float, r_max: float,
                                   min_attempts: int) -> tuple[jax.Array, jax.Array]:
    """(labels [G] float32: 1 exactly where r_min ≤ successes / attempts ≤ r_max among the
    labelled goals, labelled [G] bool: attempts ≥ min_attempts)."""
    labelled = attempts >= min_attempts
    rate = successes / jnp.maximum(attempts, 1.0)
    return (labelled & (rate >= r_min) & (rate <= r_max)).astype(jnp.float32), labelled


def sample_goal_ids(state: GoalGANState, rng, n: int) -> jax.Array:
    """[n] int32 uniform over the set (with replacement): the relabelled goals."""
    return jax.random.randint(rng, (n,), 0, state.goals.shape[0])


def episode_goal_ids(state: GoalGANState, n: int) -> jax.Array:
    """[n] int32: the goals the next n episodes take, the set's order cycled from `drawn` on."""
    return state.order[(state.drawn + jnp.arange(n)) % state.goals.shape[0]]


def episode_success(distances, threshold: float, success_at: str) -> jax.Array:
    """distances [H, E] (latent distance to the goal after each of the H actions) -> [E] float32
    1 where the goal was reached: below threshold at any step, or at the last one."""
    check_choice("episode_success", "success_at", success_at, SUCCESS_AT)
    reached = distances < threshold
    return (jnp.any(reached, axis=0) if success_at == "any_step" else reached[-1]).astype(jnp.float32)


def record_episodes(state: GoalGANState, ids, success, counted) -> GoalGANState:
    """The episodes that took goals ids [E] (`episode_goal_ids`) with success [E] float32:
    attempts += 1, successes += success per goal, drawn += E, where counted [] bool (an episode
    of the pre-collection pursued a prior goal and counts for nothing)."""
    weight = counted.astype(jnp.float32)
    return state.replace(attempts=state.attempts.at[ids].add(weight),
                         successes=state.successes.at[ids].add(weight * success),
                         drawn=state.drawn + counted.astype(jnp.int32) * ids.shape[0])


def discriminator_loss(config: GoalGANConfig, discriminator, goals, labels, weights, fake) -> jax.Array:
    """E_goals[y (D − b)² + (1 − y)(D − a)²] (weights [G]: 1 for the labelled goals, the mean
    over those) + E_fake[(D − a)²]: goals [G, Z], labels [G], fake [G, Z] generated goals."""
    _, discriminator_net = _networks(config, goals.shape[-1])
    d_real = discriminator_net.apply(discriminator, goals)[:, 0]
    d_fake = discriminator_net.apply(discriminator, fake)[:, 0]
    real_terms = labels * jnp.square(d_real - LSGAN_B) + (1.0 - labels) * jnp.square(d_real - LSGAN_A)
    return (jnp.sum(weights * real_terms) / jnp.maximum(jnp.sum(weights), 1.0)
            + jnp.mean(jnp.square(d_fake - LSGAN_A)))


def generator_loss(config: GoalGANConfig, latent_dim: int, generator, discriminator, noise) -> jax.Array:
    """E_noise[(D(G(n)) − c)²]: noise [G, n]."""
    generator_net, discriminator_net = _networks(config, latent_dim)
    fake = generator_net.apply(generator, noise)
    return jnp.mean(jnp.square(discriminator_net.apply(discriminator, fake)[:, 0] - LSGAN_C))


def train_gan(state: GoalGANState, config: GoalGANConfig, labels, weights, rng) -> tuple[GoalGANState, dict]:
    """`gan_steps` alternating Adam steps of the discriminator and the generator on the goal set."""
    latent_dim = state.goals.shape[-1]
    optimizer = optax.rmsprop(config.learning_rate)

    def step(carry, key):
        generator, discriminator, generator_opt, discriminator_opt = carry
        noise = jax.random.normal(key, (state.goals.shape[0], config.noise_dim))
        fake = _networks(config, latent_dim)[0].apply(generator, noise)
        d_loss, d_grads = jax.value_and_grad(lambda d: discriminator_loss(
            config, d, state.goals, labels, weights, fake))(discriminator)
        updates, discriminator_opt = optimizer.update(d_grads, discriminator_opt, discriminator)
        discriminator = optax.apply_updates(discriminator, updates)
        g_loss, g_grads = jax.value_and_grad(lambda g: generator_loss(
            config, latent_dim, g, discriminator, noise))(generator)
        updates, generator_opt = optimizer.update(g_grads, generator_opt, generator)
        return (optax.apply_updates(generator, updates), discriminator, generator_opt, discriminator_opt), (d_loss, g_loss)

    (generator, discriminator, generator_opt, discriminator_opt), (d_losses, g_losses) = jax.lax.scan(
        step, (state.generator, state.discriminator, state.generator_opt, state.discriminator_opt),
        jax.random.split(rng, config.gan_steps))
    state = state.replace(generator=generator, discriminator=discriminator, generator_opt=generator_opt,
                          discriminator_opt=discriminator_opt)
    return state, {"gan_discriminator_loss": d_losses[-1], "gan_generator_loss": g_losses[-1]}


def keep_good_goals(state: GoalGANState, config: GoalGANConfig, labels) -> GoalGANState:
    """The good goals (labels 1) at least old_goal_min_distance from every old goal join the old
    goals, one after another (while there is room)."""
    capacity = state.old_goals.shape[0]

    def add(carry, inputs):
        old, observations, count = carry
        goal, observation, good = inputs
        held = jnp.arange(capacity) < count
        nearest = jnp.min(jnp.where(held, jnp.linalg.norm(old - goal, axis=-1), jnp.inf))
        join = (good > 0) & (nearest >= config.old_goal_min_distance) & (count < capacity)
        slot = jnp.minimum(count, capacity - 1)
        old = old.at[slot].set(jnp.where(join, goal, old[slot]))
        observations = observations.at[slot].set(jnp.where(join, observation, observations[slot]))
        return (old, observations, count + join.astype(jnp.int32)), None

    (old, observations, count), _ = jax.lax.scan(
        add, (state.old_goals, state.old_observations, state.old_count), (state.goals, state.goal_observations, labels))
    return state.replace(old_goals=old, old_observations=observations, old_count=count)


def new_goal_set(state: GoalGANState, config: GoalGANConfig, decode_fn, rng) -> GoalGANState:
    """gan_goals from the generator (plus the jitter, σ = goal_noise_norm / √Z per dimension) and
    replayed_goals from the old goals (generator goals while there are none), in a new random
    order; decode_fn: latents [n, Z] -> observations [n, *O]."""
    noise_key, jitter_key, old_key, order_key = jax.random.split(rng, 4)
    latent_dim = state.goals.shape[-1]
    generator_net, _ = _networks(config, latent_dim)
    size = config.goal_set_size
    sigma = config.goal_noise_norm / math.sqrt(latent_dim)
    noise = jax.random.normal(noise_key, (size, config.noise_dim))
    fresh = generator_net.apply(state.generator, noise) + sigma * jax.random.normal(jitter_key, (size, latent_dim))
    fresh_observations = decode_fn(fresh)  # [G, *O]: the first gan_goals, and the fallback for old goals
    old_ids = jax.random.randint(old_key, (size,), 0, jnp.maximum(state.old_count, 1))
    use_old = (jnp.arange(size) >= config.gan_goals) & (state.old_count > 0)
    mask = use_old.reshape((size,) + (1,) * (fresh_observations.ndim - 1))
    goals = jnp.where(use_old[:, None], state.old_goals[old_ids], fresh)
    observations = jnp.where(mask, state.old_observations[old_ids], fresh_observations)
    return state.replace(goals=goals, goal_observations=observations,
                         order=jax.random.permutation(order_key, size).astype(jnp.int32),
                         drawn=jnp.zeros((), jnp.int32), attempts=jnp.zeros_like(state.attempts),
                         successes=jnp.zeros_like(state.successes))


def label_round(state: GoalGANState, config: GoalGANConfig, decode_fn, rng) -> tuple[GoalGANState, dict]:
    """Labels, the GAN's training, the old goals and a new goal set (module docstring). Metrics
    of []: gan_labelled_fraction (goals with min_attempts), gan_good_fraction and
    gan_success_rate (over the labelled goals)."""
    train_key, set_key = jax.random.split(rng)
    labels, labelled = intermediate_difficulty_labels(state.attempts, state.successes, config.r_min, config.r_max,
                                                      config.min_attempts)
    state, metrics = train_gan(state, config, labels, labelled.astype(jnp.float32), train_key)
    rate = state.successes / jnp.maximum(state.attempts, 1.0)
    count = jnp.maximum(jnp.sum(labelled), 1)
    metrics = dict(metrics, gan_good_fraction=jnp.sum(labels) / count,
                   gan_labelled_fraction=jnp.mean(labelled.astype(jnp.float32)),
                   gan_success_rate=jnp.sum(jnp.where(labelled, rate, 0.0)) / count)
    state = keep_good_goals(state, config, labels)
    state = new_goal_set(state, config, decode_fn, set_key)
    return state, dict(metrics, gan_old_goals=state.old_count.astype(jnp.float32))


def refresh(state: GoalGANState, encode_fn) -> GoalGANState:
    """The set's and the old goals' latents re-encoded from their observations."""
    return state.replace(goals=encode_fn(state.goal_observations).astype(jnp.float32),
                         old_goals=encode_fn(state.old_observations).astype(jnp.float32))


# ----------------------------------------------------------------------------- the method (`skewfit_jax.method`)


def init_state(spec, model_state, rng) -> dict:
    """{"goal_gan": the run's GoalGANState}, its first goal set drawn from the VAE prior."""
    settings = spec.config.goal_gan
    goals = spec.model.sample_prior_goals(model_state, stream_key(rng, 4), settings.goal_set_size)
    return {"goal_gan": init_goal_gan(stream_key(rng, 3), settings, goals, spec.model.decode_goals(model_state, goals))}


def episode_goals(spec, run, rng, n: int):
    """(latents [n, Z], observations [n, *O], available []): the goals the next n episodes take
    (`episode_goal_ids`: the set without replacement; rng unused)."""
    state = run.baseline["goal_gan"]
    ids = episode_goal_ids(state, n)
    return state.goals[ids], state.goal_observations[ids], jnp.ones((), bool)


def relabel_goals(spec, run, rng, n: int) -> jax.Array:
    """[n, Z] uniform over the goal set."""
    state = run.baseline["goal_gan"]
    return state.goals[sample_goal_ids(state, rng, n)]


def after_episode(spec, run, clock, distances):
    """Counts the episode each env just ran: it took the set's goals `episode_goal_ids` (the
    ones `episode_goals` gave it), succeeded per `episode_success` on distances [H, E] (the
    latent distance to the goal after each action), and counts only once the pre-collection,
    whose episodes pursue prior goals, is over."""
    settings, state = spec.config.goal_gan, run.baseline["goal_gan"]
    ids = episode_goal_ids(state, distances.shape[1])
    success = episode_success(distances, settings.success_threshold, settings.success_at)
    counted = clock.env_steps >= spec.config.pre_collection_env_steps
    return run.replace(baseline={**run.baseline, "goal_gan": record_episodes(state, ids, success, counted)})


def label_round_due(spec, clock):
    """[] bool: at the end of every iterations_per_goal_set-th iteration after the pre-collection."""
    config = spec.config
    counted = clock.env_steps + config.env_steps_per_iteration - config.pre_collection_env_steps
    return (counted > 0) & (counted % (config.goal_gan.iterations_per_goal_set * config.env_steps_per_iteration) == 0)


def run_label_round(spec, run, clock, state: dict, rng):
    """The label round (`label_round`) on state["goal_gan"], decoding with run's model; metrics `gan_*`."""
    gan_state, metrics = label_round(state["goal_gan"], spec.config.goal_gan,
                                     lambda z: spec.model.decode_goals(run.model, z), rng)
    return {**state, "goal_gan": gan_state}, metrics


def refresh_latents(spec, run, encode):
    return run.replace(baseline={**run.baseline, "goal_gan": refresh(run.baseline["goal_gan"], encode)})


def validate(config) -> None:
    gan = config.goal_gan
    if gan.goal_set_size * gan.min_attempts > config.episodes_per_goal_set:
        raise ValueError(
            f"LearnerConfig.goal_gan: gan_goals + replayed_goals = {gan.goal_set_size} goals × min_attempts="
            f"{gan.min_attempts} needs more than the {config.episodes_per_goal_set} episodes a goal set gets "
            f"(num_envs={config.num_envs} · episodes_per_iteration={config.episodes_per_iteration} · "
            f"goal_gan.iterations_per_goal_set={gan.iterations_per_goal_set}); at most "
            f"{config.episodes_per_goal_set // gan.min_attempts} goals (goal_gan.goal_set_sizes)")


METHOD = Method(name="goal_gan", init_state=init_state, exploration_goals=episode_goals, relabel_goals=relabel_goals,
                after_episode=after_episode, rounds=(Round("gan", "gan_label_round", label_round_due, run_label_round),),
                refresh_latents=refresh_latents, validate=validate)  # LearnerConfig(goal_source="goal_gan")
