"""The fused Skew-Fit learner: rollout → render → encode → replay → SAC → VAE → skew, in one jit.

`make_train(config, env, model, sac_config, eval_goals)` closes over static settings and
returns pure functions of ONE carry pytree (`LearnerCarry`):

    carry = trainer.init(rng, alphas [A], num_seeds S)        leaves [A, S, ...] + a shared Clock
    carry, out = trainer.run_chunk(carry)                      (jitted, carry donated)
        lax.scan over `iterations_per_evaluation` iterations of every run, then one evaluation
    carry, evaluation = trainer.evaluate(carry)                (jitted, carry donated)

One ITERATION of one run (`learner_config` module docstring has the counts):
  1. rollout: E envs × `episodes_per_iteration` episodes × H steps (`lax.scan`); at every
     step the observation (image rendered inside env.step, or the 2-D state) is encoded
     (z_obs = encoder mean), the stochastic policy acts on (z_obs, z_goal), and the frame,
     action, z_obs and z_goal are written to the replay buffer; after H steps the final
     frame is written (H + 1 frames per episode) and the next episode begins with new goals
     per env from the configured source (`goal_source`): the skewed buffer (latents of
     buffer slots drawn from p_skewed) or the VAE prior.
  2. SAC: `sac_updates_per_env_step` updates per env step, as `sac_update_block` over
     presampled [k, B] blocks of relabelled batches (20 % rollout goal, 50 % sampled goal
     from the same source as exploration, 30 % future state of the same episode; reward
     −‖z_goal − z_next‖ recomputed per batch from the buffer's current latents), once the
     run has `min_env_steps_before_training` env steps. RL transitions are uniform.
  3. VAE (when the paper's schedule says so, `learner_config.VAESchedule`): Adam steps on
     batches from the goal-sampling distribution (uniform over the written slots during
     the MLE epochs, p_skewed after), then the latents of every written slot are re-encoded
     and the skew weights p̂^alpha over the (now scored) slots and their CDF are recomputed
     (only written slots are processed: `replay.map_written_slots`); slots written after
     this refresh have weight 0 until the next one.

Goal-sampling distribution over buffer slots (exploration goals, relabelled goals, VAE
batches): p_skewed (the CDF cached at the last refresh) when the last refresh computed
skewed weights AND alpha != 0; otherwise uniform over every written slot. alpha = 0 is
therefore exactly RIG: uniform everywhere, the density never enters.
The very first goals (nothing written yet) come from the prior; that is the only use of
the prior under `goal_source="skewed_buffer"`.

Vectorisation. Runs (alpha × seed) are `jax.vmap`-ed twice over the leading [A, S] axes;
alpha is an array in each run, so one program trains Skew-Fit and RIG side by side. The
schedule lives in a `Clock` that is NOT vmapped (all runs share it: same config, same
env-step count), so the schedule's `lax.cond`s keep a scalar predicate under vmap and
really skip the SAC warm-up, the VAE phase and the density pass instead of computing both
branches and selecting.

Evaluation (end of every chunk): `num_eval_envs` episodes with the DETERMINISTIC policy on
goals of the env's evaluation set (goal images encoded by the current encoder), cycling
through the set in order so every run sees the same goals; the evaluation envs keep their
own simulator state between evaluations (reset-free tasks stay reset-free). Reported:
`final_<metric>` = mean over the episodes of the env's metrics at the last step, and
`final_latent_distance`.

Shapes (per run): E envs, H steps, Z latent dim, A action dim, N = replay_capacity slots,
obs [*O] = [48, 48, 3] uint8 images or [2] float32 states.
    RunState.env_state       GoalEnvState with leading [E]
    RunState.goal_latents    [E, Z] float32 current exploration goals
    RunState.eval_env_state  GoalEnvState with leading [num_eval_envs]
    RunState.replay          ReplayBuffer (C = N / E rows × E envs)
    RunState.skew_cdf        [N] float32 CDF of p_skewed cached at the last refresh
    RunState.alpha           [] float32
Per-iteration metrics are scalars per run ([T, A, S] per chunk), with per-iteration phase
flags [T] saying which groups were measured.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_mjx.base import Goal, index_goal
from skewfit_jax import replay as replay_lib
from skewfit_jax import skew
from skewfit_jax.learner_config import LearnerConfig
from skewfit_jax.observation_models import ObservationModel
from skewfit_jax.sac import SACBatch, SACConfig, init_sac, policy_action, sac_update_block

Metrics = dict[str, jax.Array]


@struct.dataclass
class Clock:
    """Schedule state shared by every run (never vmapped). All [] arrays."""

    iteration: jax.Array  # int32, iterations completed
    env_steps: jax.Array  # int32, env steps per run so far (over its E envs)
    vae_phases: jax.Array  # int32, VAE phases run so far
    skew_weights_ready: jax.Array  # bool, the last refresh computed p̂^alpha weights
    evaluations: jax.Array  # int32, evaluations run so far


@struct.dataclass
class RunState:
    """One (alpha, seed) run; shapes in the module docstring."""

    rng: jax.Array
    alpha: jax.Array
    env_state: Any
    goal_latents: jax.Array
    eval_env_state: Any
    replay: replay_lib.ReplayBuffer
    skew_cdf: jax.Array
    model: Any
    sac: Any


@struct.dataclass
class LearnerCarry:
    """THE carry: runs with leading [A, S] axes, and the shared clock."""

    runs: RunState
    clock: Clock


class ChunkOutputs(NamedTuple):
    """What one `run_chunk` returns besides the carry.

    iteration_metrics: dict name -> [T, A, S] float32, one value per iteration and run.
    phase_flags: dict group -> [T] bool ("sac", "vae", "skew"): whether the metrics named
      `<group>_*` were measured in that iteration (other groups are always measured).
    evaluation: dict name -> [A, S] float32, the evaluation at the end of the chunk.
    clock: the Clock after the chunk.
    """

    iteration_metrics: Metrics
    phase_flags: dict[str, jax.Array]
    evaluation: Metrics
    clock: Clock


PHASES = ("rollout", "sac", "vae", "refresh", "density", "evaluate")


class Trainer(NamedTuple):
    config: LearnerConfig
    model: ObservationModel
    sac_config: SACConfig
    replay_config: replay_lib.ReplayConfig
    init: Callable  # (rng, alphas, num_seeds) -> LearnerCarry   (jitted; num_seeds static)
    run_chunk: Callable  # carry -> (carry, ChunkOutputs)        (jitted, donates carry)
    evaluate: Callable  # carry -> (carry, evaluation [A, S])    (jitted, donates carry)
    sample_goal_observations: Callable  # (carry, rng, n) -> [A, S, n, *O]  (jitted; n static)
    goal_sampling_cdf: Callable  # (run, clock) -> [N] unnormalised CDF (one run; for tests)
    vae_batches_due: Callable  # (env_steps_before, env_steps_after) -> [] int32
    phases: dict  # name -> carry -> (carry, metrics [A, S]); one phase alone (jitted, for profiling)


def vae_batches_due(schedule, max_epoch_ends: int, env_steps_before, env_steps_after):
    """VAE batches due for the epochs ending in (env_steps_before, env_steps_after]. [] int32.

    Array version of `VAESchedule.batches_at_epoch_end`, summed over at most
    `max_epoch_ends` (static) epoch ends."""
    period = schedule.epoch_env_steps
    first_epoch = env_steps_before // period + 1
    total = jnp.zeros((), jnp.int32)
    for offset in range(max_epoch_ends):
        epoch = first_epoch + offset
        if schedule.slow_after_epoch is None:
            trains = jnp.ones((), bool)
        else:
            trains = (epoch <= schedule.slow_after_epoch) | (epoch % schedule.slow_every_epochs == 0)
        batches = jnp.where(epoch <= schedule.mle_epochs, schedule.mle_batches,
                            jnp.where(trains, schedule.skew_batches, 0))
        total = total + jnp.where(epoch * period <= env_steps_after, batches, 0).astype(jnp.int32)
    return total


def _zeros_like_output(fn, *args):
    """Zeros with the structure, shapes and dtypes of fn(*args) (traced abstractly only)."""
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn, *args))


def _validate_alphas(alphas) -> np.ndarray:
    values = np.asarray(alphas, np.float32).reshape(-1)
    if values.size < 1:
        raise ValueError("alphas must hold at least one value")
    skew.validate_alpha(values)
    if len(set(values.tolist())) != values.size:
        raise ValueError(f"alphas={values.tolist()} has duplicates")
    return values


def make_train(
    config: LearnerConfig,
    env,
    model: ObservationModel,
    sac_config: SACConfig,
    eval_goals: Goal,
    buffer_metrics: Callable[[jax.Array, jax.Array], Metrics] | None = None,
) -> Trainer:
    """Build the learner's pure functions for one static configuration.

    env: a GoalEnv-compatible environment (`envs_mjx.base.GoalEnv` or
      `envs_mjx.pointmass_env.PointMassEnv`) whose `state.obs` is the observation the
      model encodes.
    eval_goals: `Goal` with leaves [G, ...]: the evaluation goal set (sim states + obs).
    buffer_metrics: optional (observations [N, *O], written [N] bool) -> dict of [],
      evaluated on each run's buffer at every evaluation (e.g. the point-mass state entropy).
    """
    if not isinstance(config, LearnerConfig):
        raise ValueError(f"config must be a LearnerConfig, got {type(config).__name__}")
    if not isinstance(sac_config, SACConfig):
        raise ValueError(f"sac_config must be an SACConfig, got {type(sac_config).__name__}")
    if env.config.episode_length != config.episode_length:
        raise ValueError(f"LearnerConfig.episode_length={config.episode_length} must equal the env's "
                         f"episode_length={env.config.episode_length}")
    obs_spec = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    if tuple(obs_spec.shape) != tuple(model.observation_shape) or obs_spec.dtype != jnp.dtype(model.observation_dtype):
        raise ValueError(f"the env's observations are {obs_spec.shape} {obs_spec.dtype} but the observation model "
                         f"'{model.name}' expects {model.observation_shape} {jnp.dtype(model.observation_dtype)}")
    goal_obs = eval_goals.image
    if goal_obs.ndim != len(model.observation_shape) + 1 or tuple(goal_obs.shape[1:]) != tuple(model.observation_shape):
        raise ValueError(f"eval_goals.image.shape={goal_obs.shape} must be [G, *{tuple(model.observation_shape)}]")
    num_eval_goals = int(goal_obs.shape[0])

    num_envs, horizon, latent_dim = config.num_envs, config.episode_length, model.latent_dim
    action_dim = int(env.action_size)
    replay_config = config.replay_config(action_dim, latent_dim, model.observation_shape, model.observation_dtype)
    schedule = config.vae_schedule
    steps_per_iteration = config.env_steps_per_iteration
    num_slots = config.replay_capacity

    def due(env_steps_before, env_steps_after):
        return vae_batches_due(schedule, config.max_epoch_ends_per_iteration, env_steps_before, env_steps_after)

    def phase_flags(clock: Clock) -> dict[str, jax.Array]:
        steps_after = clock.env_steps + steps_per_iteration
        vae = due(clock.env_steps, steps_after) > 0
        return {"sac": steps_after >= config.min_env_steps_before_training, "vae": vae,
                "skew": vae & (steps_after >= schedule.skew_start_env_steps)}

    # ------------------------------------------------------------------ init

    def init_run(rng, alpha) -> RunState:
        env_key, eval_key, model_key, sac_key, goal_key, run_key = jax.random.split(rng, 6)
        model_state = model.init(model_key)
        return RunState(
            rng=run_key,
            alpha=jnp.asarray(alpha, jnp.float32),
            env_state=jax.vmap(env.reset)(jax.random.split(env_key, num_envs)),
            goal_latents=model.sample_prior_goals(model_state, goal_key, num_envs),
            eval_env_state=jax.vmap(env.reset)(jax.random.split(eval_key, config.num_eval_envs)),
            replay=replay_lib.init_replay_buffer(replay_config),
            skew_cdf=jnp.zeros((num_slots,), jnp.float32),
            model=model_state,
            sac=init_sac(sac_key, latent_dim, latent_dim, action_dim, sac_config),
        )

    def init_grid(rng, alphas, num_seeds: int) -> LearnerCarry:
        seed_keys = jax.random.split(rng, num_seeds)  # seed s: the same key for every alpha
        runs = jax.vmap(lambda alpha: jax.vmap(lambda key: init_run(key, alpha))(seed_keys))(alphas)
        zero = jnp.zeros((), jnp.int32)
        clock = Clock(iteration=zero, env_steps=zero, vae_phases=zero, skew_weights_ready=jnp.zeros((), bool),
                      evaluations=zero)
        return LearnerCarry(runs=runs, clock=clock)

    init_grid_jit = jax.jit(init_grid, static_argnums=2)

    def init(rng, alphas, num_seeds: int) -> LearnerCarry:
        if not isinstance(num_seeds, int) or isinstance(num_seeds, bool) or num_seeds < 1:
            raise ValueError(f"num_seeds={num_seeds!r} must be an int >= 1")
        carry = init_grid_jit(rng, jnp.asarray(_validate_alphas(alphas)), num_seeds)
        # Committed to one device, as a restored checkpoint is: jit's cache keys on
        # committedness, so a fresh and a restored carry then share one compiled program.
        return jax.device_put(carry, jax.devices()[0])

    # ------------------------------------------------------------------ goals

    def goal_sampling_cdf(run: RunState, clock: Clock, buffer=None) -> jax.Array:
        """[N] unnormalised CDF over buffer slots used for goals and VAE batches (module doc)."""
        buffer = run.replay if buffer is None else buffer
        uniform_cdf = jnp.cumsum(replay_lib.written_mask(buffer).reshape(-1).astype(jnp.float32))
        use_skew = clock.skew_weights_ready & (run.alpha != 0.0)
        return jnp.where(use_skew, run.skew_cdf, uniform_cdf)

    def goal_sampler(run: RunState, clock: Clock, buffer) -> Callable[[jax.Array, int], jax.Array]:
        """(rng, n) -> [n, Z] goal latents from the configured source."""
        if config.goal_source == "prior":
            return lambda rng, n: model.sample_prior_goals(run.model, rng, n)
        cdf = goal_sampling_cdf(run, clock, buffer)
        latents = replay_lib.flat_latents(buffer)
        return lambda rng, n: latents[skew.sample_indices(rng, cdf, n)]

    # ------------------------------------------------------------------ 1. rollout

    def run_episode(run: RunState, clock: Clock, rng) -> tuple[RunState, jax.Array]:
        step_key, goal_key = jax.random.split(rng)

        def env_step(carry, inputs):
            env_state, buffer = carry
            t, key = inputs
            observations = env_state.obs  # [E, *O]
            z_obs = model.encode(run.model, observations)  # [E, Z]
            actions = policy_action(run.sac.policy_params, z_obs, run.goal_latents, key, False, sac_config)
            buffer = replay_lib.add_step(buffer, observations, actions, z_obs, run.goal_latents,
                                         jnp.full((num_envs,), t == 0))
            return (jax.vmap(env.step)(env_state, actions), buffer), None

        (env_state, buffer), _ = jax.lax.scan(
            env_step, (run.env_state, run.replay), (jnp.arange(horizon), jax.random.split(step_key, horizon)))
        final_observations = env_state.obs
        z_final = model.encode(run.model, final_observations)
        buffer = replay_lib.add_step(buffer, final_observations, jnp.zeros((num_envs, action_dim), jnp.float32),
                                     z_final, run.goal_latents, jnp.zeros((num_envs,), bool))
        final_latent_distance = jnp.mean(jnp.linalg.norm(z_final - run.goal_latents, axis=-1))
        next_goals = goal_sampler(run, clock, buffer)(goal_key, num_envs)
        # The env's own goal is irrelevant to the learner (it acts on latent goals): keep it.
        env_state = jax.vmap(env.begin_episode)(env_state, env_state.goal)
        return run.replace(env_state=env_state, replay=buffer, goal_latents=next_goals), final_latent_distance

    def rollout(run: RunState, clock: Clock, rng) -> tuple[RunState, Metrics]:
        run, distances = jax.lax.scan(lambda r, key: run_episode(r, clock, key), run,
                                      jax.random.split(rng, config.episodes_per_iteration))
        return run, {"exploration_final_latent_distance": jnp.mean(distances)}

    # ------------------------------------------------------------------ 2. SAC

    def sac_phase(run: RunState, clock: Clock, rng) -> tuple[RunState, Metrics]:
        sampler = goal_sampler(run, clock, run.replay)
        block_size = config.sac_updates_per_block

        def update_block(sac_state, key):
            batch_key, update_key = jax.random.split(key)
            batches = jax.vmap(lambda k: replay_lib.sample_rl_batch(
                run.replay, k, config.sac_batch_size, sampler, config.relabel_fractions))(
                jax.random.split(batch_key, block_size))  # fields [k, B, ...]
            block = SACBatch(obs=batches.z_obs, action=batches.action, next_obs=batches.z_next,
                             goal=batches.z_goal, reward=config.reward_scale * batches.reward)
            sac_state, metrics = sac_update_block(sac_state, block, update_key)
            return sac_state, dict(metrics, relabelled_reward=jnp.mean(batches.reward))

        num_blocks = config.sac_updates_per_iteration // block_size
        sac_state, metrics = jax.lax.scan(update_block, run.sac, jax.random.split(rng, num_blocks))
        return run.replace(sac=sac_state), {f"sac_{name}": jnp.mean(value) for name, value in metrics.items()}

    # ------------------------------------------------------------------ 3. VAE + refresh

    def skewed_weights(run: RunState, rng) -> tuple[RunState, Metrics]:
        def chunk_log_density(frames, start):  # written slots only; one key per chunk
            return model.log_density(run.model, frames, jax.random.fold_in(rng, start))

        num_slots = replay_lib.flat_frames(run.replay).shape[0]
        log_density = replay_lib.map_written_slots(run.replay, chunk_log_density, config.encode_chunk_size,
                                                   jnp.zeros((num_slots,), jnp.float32))  # [N]
        valid = replay_lib.skew_valid_mask(run.replay)
        # alpha = 0: exactly uniform whatever the density (0 · inf would be NaN).
        log_weights = skew.skew_log_weights(jnp.where(run.alpha == 0.0, 0.0, log_density), run.alpha, valid)
        weights = jnp.exp(log_weights)
        num_valid = jnp.maximum(jnp.sum(valid), 1)
        finite_valid = valid & jnp.isfinite(log_density)
        mean_log_density = jnp.sum(jnp.where(finite_valid, log_density, 0.0)) / jnp.maximum(jnp.sum(finite_valid), 1)
        metrics = {
            "skew_nonfinite_log_density": skew.count_nonfinite(log_density, valid).astype(jnp.float32),
            "skew_mean_log_density": mean_log_density,
            "skew_effective_sample_fraction": 1.0 / (num_valid * jnp.sum(jnp.square(weights))),
        }
        return run.replace(skew_cdf=skew.skew_cdf(log_weights)), metrics

    def uniform_weights(run: RunState, rng) -> tuple[RunState, Metrics]:
        cdf = jnp.cumsum(replay_lib.skew_valid_mask(run.replay).astype(jnp.float32))
        zeros = _zeros_like_output(lambda r, k: skewed_weights(r, k)[1], run, rng)
        return run.replace(skew_cdf=cdf / jnp.maximum(cdf[-1], 1.0)), zeros

    def vae_phase(run: RunState, clock: Clock, rng, num_batches, skew_now) -> tuple[RunState, Metrics]:
        train_key, density_key = jax.random.split(rng)
        observations = replay_lib.flat_frames(run.replay)  # [N, *O]
        written = replay_lib.written_mask(run.replay).reshape(-1)
        model_state = model.prepare_fit(run.model, observations, written)
        cdf = goal_sampling_cdf(run, clock)

        def train_batch(i, carry):
            model_state, sums = carry
            index_key, step_key = jax.random.split(jax.random.fold_in(train_key, i))
            batch = observations[skew.sample_indices(index_key, cdf, config.vae_batch_size)]
            model_state, metrics = model.train_step(model_state, batch, step_key)
            return model_state, jax.tree.map(jnp.add, sums, metrics)

        metric_sums = _zeros_like_output(lambda m, b, k: model.train_step(m, b, k)[1], model_state,
                                         observations[:config.vae_batch_size], train_key)
        model_state, metric_sums = jax.lax.fori_loop(0, num_batches, train_batch, (model_state, metric_sums))
        vae_metrics = {name if name.startswith("vae_") else f"vae_{name}": value / jnp.maximum(num_batches, 1)
                       for name, value in metric_sums.items()}
        vae_metrics["vae_batches"] = num_batches.astype(jnp.float32)
        run, skew_metrics = refresh(run.replace(model=model_state), density_key, skew_now)
        return run, {**vae_metrics, **skew_metrics}

    def refresh(run: RunState, rng, skew_now) -> tuple[RunState, Metrics]:
        """Re-encode every written slot with the current model, then the goal-sampling
        weights: p̂^alpha (density pass) if skew_now, else uniform over the valid slots."""
        buffer = replay_lib.refresh_latents(run.replay, lambda obs: model.encode(run.model, obs),
                                            config.encode_chunk_size)
        return jax.lax.cond(skew_now, skewed_weights, uniform_weights, run.replace(replay=buffer), rng)

    # ------------------------------------------------------------------ iteration

    def iterate(run: RunState, clock: Clock) -> tuple[RunState, Metrics]:
        rng, rollout_key, sac_key, vae_key = jax.random.split(run.rng, 4)
        run, rollout_metrics = rollout(run.replace(rng=rng), clock, rollout_key)
        flags = phase_flags(clock)

        def skip_sac(r, c, k):
            return r, _zeros_like_output(lambda r_, c_, k_: sac_phase(r_, c_, k_)[1], r, c, k)

        run, sac_metrics = jax.lax.cond(flags["sac"], sac_phase, skip_sac, run, clock, sac_key)
        steps_after = clock.env_steps + steps_per_iteration
        num_batches = due(clock.env_steps, steps_after)
        skew_now = steps_after >= schedule.skew_start_env_steps

        def skip_vae(r, c, k, n, s):
            return r, _zeros_like_output(lambda *a: vae_phase(*a)[1], r, c, k, n, s)

        run, vae_metrics = jax.lax.cond(flags["vae"], vae_phase, skip_vae, run, clock, vae_key, num_batches, skew_now)
        return run, {**rollout_metrics, **sac_metrics, **vae_metrics}

    def advance_clock(clock: Clock) -> Clock:
        flags = phase_flags(clock)
        return clock.replace(
            iteration=clock.iteration + 1,
            env_steps=clock.env_steps + steps_per_iteration,
            vae_phases=clock.vae_phases + flags["vae"].astype(jnp.int32),
            skew_weights_ready=jnp.where(flags["vae"], flags["skew"], clock.skew_weights_ready),
        )

    def over_runs(fn):
        """fn(run, clock) vmapped over the [A, S] run axes with the clock shared."""
        return jax.vmap(jax.vmap(fn, in_axes=(0, None)), in_axes=(0, None))

    def iterate_all(carry: LearnerCarry, _):
        runs, metrics = over_runs(iterate)(carry.runs, carry.clock)
        flags = phase_flags(carry.clock)
        return LearnerCarry(runs=runs, clock=advance_clock(carry.clock)), (metrics, flags)

    # ------------------------------------------------------------------ evaluation

    def evaluate_run(run: RunState, clock: Clock) -> tuple[RunState, Metrics]:
        goal_ids = (clock.evaluations * config.num_eval_envs + jnp.arange(config.num_eval_envs)) % num_eval_goals
        goals = index_goal(eval_goals, goal_ids)  # leaves [num_eval_envs, ...]
        z_goal = model.encode(run.model, goals.image)
        env_state = jax.vmap(env.begin_episode)(run.eval_env_state, goals)

        def env_step(env_state, _):
            z_obs = model.encode(run.model, env_state.obs)
            actions = policy_action(run.sac.policy_params, z_obs, z_goal, None, True, sac_config)
            return jax.vmap(env.step)(env_state, actions), None

        env_state, _ = jax.lax.scan(env_step, env_state, None, length=horizon)
        metrics = {f"final_{name}": jnp.mean(value.astype(jnp.float32)) for name, value in env_state.metrics.items()}
        metrics["final_latent_distance"] = jnp.mean(
            jnp.linalg.norm(model.encode(run.model, env_state.obs) - z_goal, axis=-1))
        if buffer_metrics is not None:
            written = replay_lib.written_mask(run.replay).reshape(-1)
            extra = buffer_metrics(replay_lib.flat_frames(run.replay), written)
            metrics.update({f"buffer_{name}": value for name, value in extra.items()})
        return run.replace(eval_env_state=env_state), metrics

    def evaluate_all(carry: LearnerCarry) -> tuple[LearnerCarry, Metrics]:
        runs, metrics = over_runs(evaluate_run)(carry.runs, carry.clock)
        return LearnerCarry(runs=runs, clock=carry.clock.replace(evaluations=carry.clock.evaluations + 1)), metrics

    def run_chunk(carry: LearnerCarry) -> tuple[LearnerCarry, ChunkOutputs]:
        carry, (metrics, flags) = jax.lax.scan(iterate_all, carry, None, length=config.iterations_per_evaluation)
        carry, evaluation = evaluate_all(carry)
        return carry, ChunkOutputs(iteration_metrics=metrics, phase_flags=flags, evaluation=evaluation,
                                   clock=carry.clock)

    def phase_alone(name: str):
        """One phase of an iteration for every run, outside the schedule, for profiling
        (`experiments.bench_learner --phases`): "rollout" (E envs × episodes × H steps and
        the replay writes), "sac" (`sac_updates_per_iteration` updates), "vae" (the skewed
        phase: `skew_batches` VAE batches, latent refresh, density pass and weights),
        "refresh" (its last part: latent refresh, density pass and weights), "density"
        (the density pass and weights alone), "evaluate". The clock is not advanced and
        the runs' rng keys are not split, so repeated calls repeat the same work (timing
        only, not training)."""

        phase = {
            "rollout": rollout,
            "sac": sac_phase,
            "vae": lambda run, clock, key: vae_phase(run, clock, key, jnp.asarray(schedule.skew_batches, jnp.int32),
                                                     jnp.asarray(True)),
            "refresh": lambda run, clock, key: refresh(run, key, jnp.asarray(True)),
            "density": lambda run, clock, key: skewed_weights(run, key),
            "evaluate": lambda run, clock, key: evaluate_run(run, clock),
        }[name]

        def one_run(run: RunState, clock: Clock):
            return phase(run, clock, jax.random.fold_in(run.rng, 1))

        def apply(carry: LearnerCarry):
            runs, metrics = over_runs(one_run)(carry.runs, carry.clock)
            return carry.replace(runs=runs), metrics

        return jax.jit(apply, donate_argnums=0)

    def sample_goal_observations(carry: LearnerCarry, rng, n: int):
        return over_runs(lambda run, _: model.sample_goal_observations(run.model, rng, n))(carry.runs, carry.clock)

    return Trainer(
        config=config, model=model, sac_config=sac_config, replay_config=replay_config, init=init,
        run_chunk=jax.jit(run_chunk, donate_argnums=0),
        evaluate=jax.jit(evaluate_all, donate_argnums=0),
        sample_goal_observations=jax.jit(sample_goal_observations, static_argnums=2),
        goal_sampling_cdf=goal_sampling_cdf,
        vae_batches_due=due,
        phases={name: phase_alone(name) for name in PHASES},
    )


def summarise_chunk(outputs: ChunkOutputs) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Host-side reduction of a chunk: (train means [A, S] over the iterations in which each
    metric was measured — NaN if never —, evaluation [A, S]); numpy arrays."""
    metrics = jax.device_get(outputs.iteration_metrics)
    flags = jax.device_get(outputs.phase_flags)
    train = {}
    for name, values in metrics.items():
        group = name.split("_", 1)[0]
        mask = np.asarray(flags[group], bool) if group in flags else np.ones(values.shape[0], bool)
        train[name] = values[mask].mean(axis=0) if mask.any() else np.full(values.shape[1:], np.nan, np.float32)
    return train, {name: np.asarray(value) for name, value in jax.device_get(outputs.evaluation).items()}
