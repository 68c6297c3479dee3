"""The comparison methods' state and their steps inside an iteration (`skewfit_jax.baselines`).

A run's `RunState.baseline` is a dict holding what its configuration uses, and nothing for
Skew-Fit, RIG and RIG + HER:

    "count_projection"  [k, Z]               goal-independent SimHash matrix   (exploration_bonus="count")
    "icm"               ICMState             forward / inverse models          (exploration_bonus="icm")
    "goal_buffer"       DiverseGoalBuffer    DISCERN's diverse goals           (goal_source="diverse_buffer")
    "discern"           DiscernState         the learned reward's embedding    (reward="discern")
    "goal_gan"          GoalGANState         the GAN and its goal set          (goal_source="goal_gan")

Where each step runs in an iteration (`skewfit_jax.learner.iteration`):
    rollout      the episodes' goals (`goal_distribution.exploration_goals`); after each
                 episode the goal GAN counts its goals' attempts and successes (`after_episode`)
    after it     candidates into the goal buffer; the GAN's label round when due (`after_rollout`)
    SAC          every block of updates: rewards (`reward_function`: the latent distance or
                 DISCERN's reward at episode ends, plus the count or ICM bonus), then the ICM / DISCERN steps
                 on the same block (`train_on_block`)
    refresh      the latents these hold re-encoded with the new encoder (`refresh_latents`)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from skewfit_jax import replay as replay_lib
from skewfit_jax.baselines import count_bonus, discern_reward, diverse_goals, goal_gan, icm
from skewfit_jax.learner.carry import Clock, LearnerSpec, Metrics, RunState
from skewfit_jax.learner.schedule import phase_flags, phase_if


def init_baseline_state(spec: LearnerSpec, model_state, rng) -> dict:
    """The `RunState.baseline` dict of a fresh run (module docstring)."""
    config, latent_dim = spec.config, spec.model.latent_dim
    count_key, icm_key, discern_key, gan_key, prior_key = jax.random.split(rng, 5)
    state = {}
    if config.exploration_bonus == "count":
        state["count_projection"] = count_bonus.init_projection(count_key, config.count.bits, latent_dim)
    if config.exploration_bonus == "icm":
        state["icm"] = icm.init_icm(icm_key, latent_dim, spec.replay_config.action_dim, config.icm)
    if config.goal_source == "diverse_buffer":
        state["goal_buffer"] = diverse_goals.init_goal_buffer(config.goal_buffer.size, latent_dim,
                                                              spec.model.observation_shape,
                                                              spec.model.observation_dtype)
    if config.reward == "discern":
        state["discern"] = discern_reward.init_discern(discern_key, latent_dim, config.discern)
    if config.goal_source == "goal_gan":
        goals = spec.model.sample_prior_goals(model_state, prior_key, config.goal_gan.goal_set_size)
        state["goal_gan"] = goal_gan.init_goal_gan(gan_key, config.goal_gan, goals,
                                                   spec.model.decode_goals(model_state, goals))
    return state


def tracks_episode_distances(spec: LearnerSpec) -> bool:
    """Whether the rollout hands `after_episode` each step's latent distance to the goal."""
    return spec.config.goal_source == "goal_gan"


def after_episode(spec: LearnerSpec, run: RunState, clock: Clock, distances) -> RunState:
    """The goal GAN counts the episode each env just ran: it took the set's goals
    `episode_goal_ids` (the ones `exploration_goals` gave it), succeeded per
    `goal_gan.episode_success` on distances [H, E] (the latent distance to the goal after each
    action), and counts only once the pre-collection, whose episodes pursue prior goals, is over."""
    settings, state = spec.config.goal_gan, run.baseline["goal_gan"]
    ids = goal_gan.episode_goal_ids(state, distances.shape[1])
    success = goal_gan.episode_success(distances, settings.success_threshold, settings.success_at)
    counted = clock.env_steps >= spec.config.pre_collection_env_steps
    return run.replace(baseline={**run.baseline, "goal_gan": goal_gan.record_episodes(state, ids, success, counted)})


def iteration_frames(spec: LearnerSpec, buffer: replay_lib.ReplayBuffer):
    """(latents [n, Z], observations [n, *O]) of the frames the iteration's rollout wrote, in
    the order written (n = episodes_per_iteration · (H + 1) · E)."""
    config = spec.config
    steps = config.episodes_per_iteration * (config.episode_length + 1)
    rows = (buffer.steps_written - steps + jnp.arange(steps)) % buffer.capacity_per_env
    latents = buffer.latents[rows].reshape(-1, buffer.latents.shape[-1])
    return latents, buffer.frames[rows].reshape((-1,) + buffer.frames.shape[2:])


def after_rollout(spec: LearnerSpec, run: RunState, clock: Clock, rng) -> tuple[RunState, Metrics]:
    """The goal buffer considers the rollout's frames; the goal GAN's label round when due.
    Metrics of [] (`goals_*`, and `gan_*` measured in label rounds only)."""
    config, state, metrics = spec.config, dict(run.baseline), {}
    if config.goal_source == "diverse_buffer":
        latents, observations = iteration_frames(spec, run.replay)
        buffer = diverse_goals.consider_all(state["goal_buffer"], latents, observations, rng, config.goal_buffer)
        state["goal_buffer"] = buffer
        metrics["goals_held"] = buffer.count.astype(jnp.float32)
        held = jnp.maximum(buffer.count, 2).astype(jnp.float32)
        metrics["goals_mean_pairwise_distance"] = diverse_goals.total_pairwise_distance(buffer) / (held * (held - 1) / 2)
    if config.goal_source == "goal_gan":
        def round_(gan_state):
            return goal_gan.label_round(gan_state, config.goal_gan,
                                        lambda z: spec.model.decode_goals(run.model, z), rng)

        state["goal_gan"], gan_metrics = phase_if("gan_label_round", phase_flags(spec, clock)["gan"], round_,
                                                   state["goal_gan"])
        metrics.update(gan_metrics)
    return run.replace(baseline=state), metrics


def reward_function(spec: LearnerSpec, run: RunState):
    """(baseline state, block of batches [k, B]) -> (rewards [k, B], metrics of []): reward_scale ×
    base + the exploration bonus. base: −latent distance (`batches.reward`), or DISCERN's
    reward (`base_reward`). The counts of the count bonus are taken once, from the buffer as
    the SAC phase finds it."""
    config = spec.config
    counts = None
    if config.exploration_bonus == "count":
        counts = count_bonus.buffer_counts(run.baseline["count_projection"], replay_lib.flat_latents(run.replay),
                                           replay_lib.written_mask(run.replay).reshape(-1))

    def rewards(state: dict, batches: replay_lib.RLBatch):
        base = base_reward(spec, state, batches)
        reward, metrics = config.reward_scale * base, {"relabelled_reward": jnp.mean(base)}
        if config.exploration_bonus == "count":
            bonus = count_bonus.count_bonus(state["count_projection"], counts, batches.z_next, config.count.scale)
        elif config.exploration_bonus == "icm":
            bonus = icm.intrinsic_reward(state["icm"], batches.z_obs, batches.action, batches.z_next)
        else:
            return reward, metrics
        return reward + bonus, dict(metrics, exploration_bonus=jnp.mean(bonus))

    return rewards


def base_reward(spec: LearnerSpec, state: dict, batches: replay_lib.RLBatch) -> jax.Array:
    """[...] the reward before the bonus: −‖z_goal − z_next‖ (`batches.reward`), or with
    reward="discern" DISCERN's max(0, ξ(z′)·ξ(g)) on the transitions into an episode's last
    frame and 0 on the others (discern.reward_steps="final", the DISCERN paper), or on every
    transition (reward_steps="every")."""
    if spec.config.reward != "discern":
        return batches.reward
    learned = discern_reward.discern_reward(state["discern"], batches.z_next, batches.z_goal)
    if spec.config.discern.reward_steps == "every":
        return learned
    return jnp.where(batches.next_is_final, learned, 0.0)


def discern_pairs(spec: LearnerSpec, run: RunState, goal_buffer, rng):
    """(final latents [b, Z], their episodes' goals [b, Z], decoys [K, Z]) for one embedding step:
    b stored transitions drawn uniformly, the last frame of each one's episode, and K decoys
    from the goal buffer."""
    settings, buffer = spec.config.discern, run.replay
    slot_key, decoy_key = jax.random.split(rng)
    rows, envs = replay_lib.sample_transition_slots(buffer, slot_key, settings.batch)
    final_rows = (rows + replay_lib.episode_end_offsets(buffer, rows, envs)) % buffer.capacity_per_env
    decoys, _ = diverse_goals.sample_goals(goal_buffer, decoy_key, settings.decoys)
    return buffer.latents[final_rows, envs], replay_lib.rollout_goal_latents(buffer, rows, envs), decoys


def train_on_block(spec: LearnerSpec, run: RunState, state: dict, batches: replay_lib.RLBatch,
                   rng) -> tuple[dict, Metrics]:
    """The baseline state after a block of SAC updates: ICM one step per batch of the block,
    DISCERN's embedding one step per batch on pairs of its own (`discern_pairs`; run: the
    buffer they come from). Metrics of [] (means over the block)."""
    config, state, metrics = spec.config, dict(state), {}
    if config.exploration_bonus == "icm":
        state["icm"], icm_metrics = jax.lax.scan(lambda s, b: icm.icm_update(s, *b), state["icm"],
                                                 (batches.z_obs, batches.action, batches.z_next))
        metrics.update({name: jnp.mean(value) for name, value in icm_metrics.items()})
    if config.reward == "discern":
        def step(discern_state, key):
            return discern_reward.discern_update(discern_state, *discern_pairs(spec, run, state["goal_buffer"], key))

        state["discern"], discern_metrics = jax.lax.scan(step, state["discern"],
                                                         jax.random.split(rng, batches.reward.shape[0]))
        metrics.update({name: jnp.mean(value) for name, value in discern_metrics.items()})
    return state, metrics


def refresh_latents(spec: LearnerSpec, run: RunState) -> RunState:
    """The goal buffer's and the GAN's goal latents re-encoded with the run's current encoder."""
    state = dict(run.baseline)
    encode = lambda obs: jax.lax.map(lambda chunk: spec.model.encode(run.model, chunk[None])[0], obs,  # noqa: E731
                                     batch_size=min(spec.config.full_buffer_chunk_size, obs.shape[0]))
    if "goal_buffer" in state:
        state["goal_buffer"] = diverse_goals.refresh(state["goal_buffer"], encode)
    if "goal_gan" in state:
        state["goal_gan"] = goal_gan.refresh(state["goal_gan"], encode)
    return run.replace(baseline=state)
