"""The phases of one iteration: rollout, SAC, VAE, and the skew refresh of every run.

The phases are module-level pure functions of a `LearnerSpec` (the static settings) and one
run's state; `iterate_run` is one iteration of one run, `iterate_all` one iteration of every
run. Where goals come from and the skew weights live in `skewfit_jax.goal_distribution`.

One ITERATION of one run (`learner_config` module docstring has the numbers):
  1. rollout (`run_episode`): E envs × `episodes_per_iteration` episodes × H steps
     (`lax.scan`). Each episode starts by drawing one goal per env from the configured
     source (`exploration_goals`): the skewed buffer (latents of buffer slots drawn from
     p_skewed) or the VAE prior. At every step the observation (image rendered inside
     env.step, or the 2-D state) is encoded (z_obs = encoder mean), the stochastic policy
     acts on (z_obs, z_goal), and the frame, action and z_obs are written to the replay
     buffer, the goal latent and the goal's observation once per episode; after H steps
     the final frame is written (H + 1 frames per episode). A method with an
     `after_episode` (`LearnerSpec.method`) gets the latent distance to the goal after each
     action.
  2. SAC (`sac_phase`): `sac_updates_per_env_step` updates per env step, as
     `sac_update_block` over presampled [k, B] blocks of relabelled batches (20 % rollout
     goal, 50 % sampled goal from `relabel_goal_source`, 30 % future state of the same
     episode; reward −‖z_goal − z_next‖ recomputed per batch from the buffer's current
     latents), once the run has `min_env_steps_before_training` env steps and the
     pre-collection is over. RL transitions are uniform.
  3. VAE (`train_vae`, when the paper's schedule says so, `learner_config.VAESchedule`):
     Adam steps on batches from the goal-sampling distribution (uniform over the written
     slots until skewed weights exist, p_skewed after), then the latents of every written
     slot AND of every stored episode goal are re-encoded (`replay.refresh_latents`), so
     every goal latent is in the current encoder's coordinates; a model with a posterior
     (the conv VAE) also stores each slot's log-variance for the density pass.
  4. skew weights (`skew_refresh`, grid level, after a VAE phase from
     `skew_start_env_steps` on): the density pass p̂ over the (now scored) slots (its
     importance sampling takes q(z|x) from step 3's encoder pass: no second encoding), the
     weights p̂^alpha and their CDF, for the runs with alpha != 0 only: alpha = 0 never
     uses them (RIG samples uniformly), so its density pass is not computed at all. Slots
     written after a refresh have weight 0 until the next one.

Goal-sampling distribution over buffer slots (exploration goals, "exploration" relabelled
goals, VAE batches): p_skewed (the CDF cached at the last refresh) when the last refresh
computed skewed weights AND alpha != 0; otherwise uniform over every written slot. alpha = 0
is therefore exactly RIG: uniform everywhere, the density never enters. Exploration goals
come from the prior while nothing is written and during the pre-collection (the release).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from skewfit_jax import replay as replay_lib
from skewfit_jax import runtime, skew
from skewfit_jax.goal_distribution import exploration_goals, goal_sampling_cdf, relabel_goal_sampler, skew_refresh
from skewfit_jax.learner.carry import Clock, LearnerCarry, LearnerSpec, Metrics, RunState, over_runs
from skewfit_jax.learner.schedule import advance_clock, batches_due, phase_flags, phase_if, traced_once, zeros_of
from skewfit_jax.sac import SACBatch, policy_action, sac_update_block

# ----------------------------------------------------------------------------- 1. rollout


def distances_after_actions(step_distances, final_distance):
    """[H, E] the latent distance to the goal after each of the H actions (frames 1 … H), from
    step_distances [H, E] (the frame each action was taken from, frames 0 … H − 1) and
    final_distance [E] (frame H)."""
    return jnp.concatenate([step_distances[1:], final_distance[None]])


def run_episode(spec: LearnerSpec, run: RunState, clock: Clock, rng) -> tuple[RunState, Metrics]:
    """One episode of every exploration env; metrics: the env's metrics at its last step
    (mean over envs) and the final latent distance to the goal."""
    config, model, env = spec.config, spec.model, spec.env
    num_envs, action_dim = config.num_envs, spec.replay_config.action_dim
    goal_key, step_key = jax.random.split(rng)
    goal_latents, goal_observations = exploration_goals(spec, run, clock, run.replay, goal_key, num_envs)
    # The env's own goal is irrelevant to the learner (it acts on latent goals): keep it.
    env_state = jax.vmap(traced_once(env.begin_episode))(run.env_state, run.env_state.goal)
    policy_params = run.sac.policy_params
    tracks_distances = spec.method.tracks_episode_distances

    def env_step(carry, inputs):
        env_state, buffer = carry
        t, key = inputs
        observations = env_state.obs  # [E, *O]
        z_obs = model.encode(run.model, observations)  # [E, Z]
        actions = policy_action(policy_params, z_obs, goal_latents, key, False, spec.sac_config)
        buffer = replay_lib.add_step(buffer, observations, actions, z_obs, goal_latents, goal_observations,
                                     jnp.full((num_envs,), t == 0))
        distance = jnp.linalg.norm(z_obs - goal_latents, axis=-1) if tracks_distances else None  # [E]
        return (jax.vmap(traced_once(env.step))(env_state, actions), buffer), distance

    (env_state, buffer), distances = jax.lax.scan(
        env_step, (env_state, run.replay), (jnp.arange(config.episode_length),
                                            jax.random.split(step_key, config.episode_length)))
    final_observations = env_state.obs
    z_final = model.encode(run.model, final_observations)
    buffer = replay_lib.add_step(buffer, final_observations, jnp.zeros((num_envs, action_dim), jnp.float32),
                                 z_final, goal_latents, goal_observations, jnp.zeros((num_envs,), bool))
    metrics = {f"exploration_final_{name}": jnp.mean(value.astype(jnp.float32))
               for name, value in env_state.metrics.items()}
    metrics["exploration_final_latent_distance"] = jnp.mean(jnp.linalg.norm(z_final - goal_latents, axis=-1))
    if tracks_distances:  # frames 1 … H: the scan's frames 1 … H − 1 and the final one, [H, E]
        final_distance = jnp.linalg.norm(z_final - goal_latents, axis=-1)
        run = spec.method.after_episode(spec, run, clock, distances_after_actions(distances, final_distance))
    return run.replace(env_state=env_state, replay=buffer), metrics


def rollout(spec: LearnerSpec, run: RunState, clock: Clock, rng) -> tuple[RunState, Metrics]:
    """`episodes_per_iteration` episodes; metrics averaged over them, plus the number of episodes."""
    config = spec.config
    run, metrics = jax.lax.scan(lambda r, key: run_episode(spec, r, clock, key), run,
                                jax.random.split(rng, config.episodes_per_iteration))
    metrics = {name: jnp.mean(value) for name, value in metrics.items()}
    metrics["exploration_episodes"] = jnp.asarray(config.num_envs * config.episodes_per_iteration, jnp.float32)
    return run, metrics


def after_rollout(spec: LearnerSpec, run: RunState, clock: Clock, flags, rng) -> tuple[RunState, Metrics]:
    """The method's steps after the rollout: its `after_rollout`, then each of its rounds where
    the schedule's flags say so (`phase_if`: zero metrics otherwise). All take the same rng."""
    method, metrics = spec.method, {}
    if method.after_rollout is not None:
        run, metrics = method.after_rollout(spec, run, clock, rng)
    for method_round in method.rounds:
        state, round_metrics = phase_if(method_round.name, flags[method_round.flag],
                                        round_phase(spec, method_round, run, clock, rng), run.baseline)
        run, metrics = run.replace(baseline=state), {**metrics, **round_metrics}
    return run, metrics


def round_phase(spec: LearnerSpec, method_round, run: RunState, clock: Clock, rng):
    """baseline state -> (state, metrics): one of the method's rounds on the run."""
    return lambda state: method_round.run(spec, run, clock, state, rng)


# ----------------------------------------------------------------------------- 2. SAC


def sac_phase(spec: LearnerSpec, run: RunState, clock: Clock, rng) -> tuple[RunState, Metrics]:
    """`sac_updates_per_iteration` updates in blocks; the rewards (`reward_function`), and the
    method's models trained on the same batches (`Method.train_on_block`; nothing for Skew-Fit
    and RIG)."""
    config, train_on_block = spec.config, spec.method.train_on_block
    sampler = relabel_goal_sampler(spec, run, clock)
    rewards_of = reward_function(spec, run)
    block_size = config.sac_updates_per_block

    def update_block(carry, key):
        sac_state, baseline_state = carry
        batch_key, update_key = jax.random.split(key)
        batches = jax.vmap(lambda k: replay_lib.sample_rl_batch(
            run.replay, k, config.sac_batch_size, sampler, config.relabel_fractions))(
            jax.random.split(batch_key, block_size))  # fields [k, B, ...]
        reward, reward_metrics = rewards_of(baseline_state, batches)
        block = SACBatch(obs=batches.z_obs, action=batches.action, next_obs=batches.z_next,
                         goal=batches.z_goal, reward=reward)
        sac_state, metrics = sac_update_block(sac_state, block, update_key)
        trained = {}
        if train_on_block is not None:
            baseline_state, trained = train_on_block(spec, run, baseline_state, batches, jax.random.fold_in(key, 2))
        return (sac_state, baseline_state), {**metrics, **reward_metrics, **trained}

    num_blocks = config.sac_updates_per_iteration // block_size
    (sac_state, baseline_state), metrics = jax.lax.scan(update_block, (run.sac, run.baseline),
                                                        jax.random.split(rng, num_blocks))
    return (run.replace(sac=sac_state, baseline=baseline_state),
            {f"sac_{name}": jnp.mean(value) for name, value in metrics.items()})


def reward_function(spec: LearnerSpec, run: RunState):
    """(baseline state, block of batches [k, B]) -> (rewards [k, B], metrics of []): reward_scale ×
    base + the exploration bonus. base: −latent distance (`batches.reward`), or the method's
    `base_reward`; the bonus: the method's `bonus`, if any (metric `exploration_bonus`). Both
    are built once per SAC phase, from the run as the phase finds it."""
    method, scale = spec.method, spec.config.reward_scale
    base_of = None if method.base_reward is None else method.base_reward(spec, run)
    bonus_of = None if method.bonus is None else method.bonus(spec, run)

    def rewards(state: dict, batches: replay_lib.RLBatch):
        base = batches.reward if base_of is None else base_of(state, batches)
        reward, metrics = scale * base, {"relabelled_reward": jnp.mean(base)}
        if bonus_of is None:
            return reward, metrics
        bonus = bonus_of(state, batches)
        return reward + bonus, dict(metrics, exploration_bonus=jnp.mean(bonus))

    return rewards


# ----------------------------------------------------------------------------- 3. VAE


def train_vae(spec: LearnerSpec, run: RunState, clock: Clock, rng, num_batches) -> tuple[RunState, Metrics]:
    """`num_batches` Adam steps on batches from the goal-sampling distribution (traced at
    `vae_matmul_precision`, `vae_loop_unroll` batches per loop iteration), then the latent
    refresh of every written slot and every stored episode goal."""
    config, model = spec.config, spec.model
    observations = replay_lib.flat_frames(run.replay)  # [N, *O]
    written = replay_lib.written_mask(run.replay).reshape(-1)
    model_state = model.prepare_fit(run.model, observations, written)
    cdf = goal_sampling_cdf(run, clock)
    # The slots of every batch the schedule can ask for, drawn in one search up front
    # (batch i: the same keys and slots as a search inside the loop would give).
    schedule = config.vae_schedule
    max_batches = config.max_epoch_ends_per_iteration * max(schedule.mle_batches, schedule.skew_batches)
    batch_keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(rng, i)))(jnp.arange(max_batches))
    batch_indices = skew.sample_index_blocks(batch_keys[:, 0], cdf, config.vae_batch_size)  # [max, B]
    unroll = config.vae_loop_unroll  # divides the batches of every phase the schedule gives (LearnerConfig)

    with runtime.matmul_precision_scope(config.vae_matmul_precision):
        train_step = jax.jit(model.train_step)  # one trace for the shape query and the loop body

        def train_batches(i, carry):  # batches [i·u, (i + 1)·u)
            model_state, sums = carry
            for j in range(unroll):
                with jax.named_scope("vae_step"):
                    batch = i * unroll + j
                    model_state, metrics = train_step(model_state, observations[batch_indices[batch]],
                                                      batch_keys[batch, 1])
                sums = jax.tree.map(jnp.add, sums, metrics)
            return model_state, sums

        metric_sums = zeros_of(jax.eval_shape(train_step, model_state, observations[:config.vae_batch_size], rng)[1])
        model_state, metric_sums = jax.lax.fori_loop(0, num_batches // unroll, train_batches,
                                                     (model_state, metric_sums))
    metrics = {name if name.startswith("vae_") else f"vae_{name}": value / jnp.maximum(num_batches, 1)
               for name, value in metric_sums.items()}
    metrics["vae_batches"] = num_batches.astype(jnp.float32)
    return refresh_run_latents(spec, run.replace(model=model_state)), metrics


def refresh_run_latents(spec: LearnerSpec, run: RunState) -> RunState:
    """The buffer's latents (and, for a model with a posterior, its log-variances, which the
    density pass reads: `goal_distribution.buffer_log_densities`), and those the comparison
    methods hold, from the current encoder, at `refresh_matmul_precision`."""
    model = spec.model
    with runtime.matmul_precision_scope(spec.config.refresh_matmul_precision):
        if model.encode_posterior is not None:
            buffer = replay_lib.refresh_latents(run.replay, lambda obs: model.encode_posterior(run.model, obs),
                                                spec.config.full_buffer_chunk_size, with_log_vars=True)
        else:
            buffer = replay_lib.refresh_latents(run.replay, lambda obs: model.encode(run.model, obs),
                                                spec.config.full_buffer_chunk_size)
        return refresh_method_latents(spec, run.replace(replay=buffer))


def refresh_method_latents(spec: LearnerSpec, run: RunState) -> RunState:
    """The latents the method holds (`Method.refresh_latents`) re-encoded with the run's current
    encoder, `full_buffer_chunk_size` observations at a time."""
    refresh = spec.method.refresh_latents
    if refresh is None:
        return run
    encode = lambda obs: jax.lax.map(lambda chunk: spec.model.encode(run.model, chunk[None])[0], obs,  # noqa: E731
                                     batch_size=min(spec.config.full_buffer_chunk_size, obs.shape[0]))
    return refresh(spec, run, encode)


# ----------------------------------------------------------------------------- iteration


def iterate_run(spec: LearnerSpec, run: RunState, clock: Clock) -> tuple[RunState, Metrics]:
    """Rollout, SAC (if due) and VAE + latent refresh (if due) of one run."""
    rng, rollout_key, sac_key, vae_key = jax.random.split(run.rng, 4)
    with jax.named_scope("rollout"):
        run, rollout_metrics = rollout(spec, run.replace(rng=rng), clock, rollout_key)
    flags = phase_flags(spec, clock)
    run, method_metrics = after_rollout(spec, run, clock, flags, jax.random.fold_in(rollout_key, 1))

    run, sac_metrics = phase_if("sac", flags["sac"], lambda r, c, k: sac_phase(spec, r, c, k), run, clock, sac_key)
    run, vae_metrics = phase_if("vae", flags["vae"], lambda r, c, k, n: train_vae(spec, r, c, k, n),
                                run, clock, vae_key, batches_due(spec, clock))
    return run, {**rollout_metrics, **method_metrics, **sac_metrics, **vae_metrics}


def iterate_all(spec: LearnerSpec, carry: LearnerCarry) -> tuple[LearnerCarry, tuple[Metrics, dict]]:
    """One iteration of every run, then the skew refresh of the skewed runs (if due)."""
    runs, metrics = over_runs(lambda run, clock: iterate_run(spec, run, clock))(carry.runs, carry.clock)
    flags = phase_flags(spec, carry.clock)

    runs, skew_metrics = phase_if("skew_refresh", flags["skew"], lambda r: skew_refresh(spec, r), runs)
    # After a VAE phase the cached weights are p̂^alpha exactly when that phase's refresh skewed.
    ready = jnp.where(flags["vae"], flags["skew"], runs.skew.ready)
    runs = runs.replace(skew=runs.skew.replace(ready=ready))
    return LearnerCarry(runs=runs, clock=advance_clock(spec, carry.clock)), ({**metrics, **skew_metrics}, flags)
