"""The fused Skew-Fit learner: rollout → render → encode → replay → SAC → VAE → skew, in one jit.

`make_train(config, env, model, sac_config, eval_goals, alphas)` closes over static settings
and returns pure functions of ONE carry pytree (`LearnerCarry`):

    carry = trainer.init(rng, num_seeds S)                     leaves [A, S, ...] + a shared Clock
    carry, out = trainer.train_chunk(carry)                    (jitted, carry donated)
        lax.scan over `iterations_per_evaluation` iterations of every run
    carry, evaluation = trainer.evaluate(carry)                (jitted, carry donated)
    carry, out = trainer.run_chunk(carry)                      the two: a chunk, then its
        evaluation unless still pre-collecting (`evaluation_due`)
    pipeline = ChunkPipeline(trainer.spec, trainer.train_chunk, trainer.evaluate)
    carry = pipeline.step(carry); pipeline.finished            what the host loop runs

Training and evaluation are two programs, not one: the evaluation is compiled once for the
untrained policy's evaluation and every later one, instead of a second time inside the
chunk (`experiments.program_census` counts both). With `overlap_evaluation` the chunk's
rollout also runs the evaluation the previous chunk owes (the policy it evaluates is the one
the rollout acts with), batched with the exploration's env steps: an evaluation is 100
sequential env steps of a few envs, latency on a GPU, and beside the rollout it costs no
sequential steps of its own. `ChunkPipeline` hands each chunk over once its evaluation is
done; `Trainer.evaluate` still runs the untrained policy's evaluation, the last one and any
that a checkpoint cannot wait for.

The phases below are module-level pure functions of a `LearnerSpec` (the static settings)
and one run's state; `iterate_all` is one iteration of every run. Where goals come from and
the skew weights live in `skewfit_jax.goal_distribution`.

One ITERATION of one run (`learner_config` module docstring has the counts):
  1. rollout (`run_episode`): E envs × `episodes_per_iteration` episodes × H steps
     (`lax.scan`). Each episode starts by drawing one goal per env from the configured
     source (`exploration_goals`): the skewed buffer (latents of buffer slots drawn from
     p_skewed) or the VAE prior. At every step the observation (image rendered inside
     env.step, or the 2-D state) is encoded (z_obs = encoder mean), the stochastic policy
     acts on (z_obs, z_goal), and the frame, action and z_obs are written to the replay
     buffer, the goal latent and the goal's observation once per episode; after H steps
     the final frame is written (H + 1 frames per episode).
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
     every goal latent is in the current encoder's coordinates.
  4. skew weights (`skew_refresh`, grid level, after a VAE phase from
     `skew_start_env_steps` on): the density pass p̂ over the (now scored) slots, the
     weights p̂^alpha and their CDF, for the runs with alpha != 0 only: alpha = 0 never
     uses them (RIG samples uniformly), so its density pass is not computed at all. Slots
     written after a refresh have weight 0 until the next one.

Goal-sampling distribution over buffer slots (exploration goals, "exploration" relabelled
goals, VAE batches): p_skewed (the CDF cached at the last refresh) when the last refresh
computed skewed weights AND alpha != 0; otherwise uniform over every written slot. alpha = 0
is therefore exactly RIG: uniform everywhere, the density never enters. Exploration goals
come from the prior while nothing is written and during the pre-collection (the release).

Vectorisation. Runs (alpha × seed) are `jax.vmap`-ed twice over the leading [A, S] axes;
alpha is an array in each run, so one program trains Skew-Fit and RIG side by side. The
schedule lives in a `Clock` that is NOT vmapped (all runs share it: same config, same
env-step count), so the schedule's `lax.cond`s keep a scalar predicate under vmap and
really skip the SAC warm-up, the VAE phase, the density pass and the evaluation instead of
computing both branches and selecting.

Evaluation (end of every chunk after the pre-collection): `num_eval_envs` episodes with the
DETERMINISTIC policy on goals of the evaluation set (goal images encoded by the current
encoder) in the configured order (`eval_goal_order`), on envs of their own or on the
exploration envs (`eval_on_exploration_envs`). Reported: `final_<metric>` = mean over the
episodes of the env's metrics at the last step, and `final_latent_distance`. The same
episodes whether they run on their own (`evaluate_policy`) or beside the next chunk's
exploration episodes (`overlap_evaluation`, `run_episode`'s lanes).

Shapes (per run): E envs, H steps, Z latent dim, A action dim, N = replay_capacity slots,
obs [*O] = [48, 48, 3] uint8 images or [2] float32 states.
    RunState.env_state       GoalEnvState with leading [E]
    RunState.eval_env_state  GoalEnvState with leading [num_eval_envs] (None when the
                             evaluation runs on the exploration envs)
    RunState.replay          ReplayBuffer (C = N / E rows × E envs, G episode slots per env)
    RunState.skew            SkewCache: cdf [N] float32 of p_skewed at the last refresh, ready []
    RunState.alpha           [] float32
Per-iteration metrics are scalars per run ([T, A, S] per chunk), with per-iteration phase
flags [T] saying which groups were measured (`skew_*` metrics are NaN for alpha = 0 runs,
which have no density pass).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_mjx.base import Goal, index_goal
from skewfit_jax import replay as replay_lib
from skewfit_jax import sharding, skew
from skewfit_jax.goal_distribution import (SkewCache, exploration_goals, goal_sampling_cdf, relabel_goal_sampler,
                                           skew_refresh)
from skewfit_jax.learner_config import LearnerConfig
from skewfit_jax.observation_models import ObservationModel
from skewfit_jax.sac import SACBatch, SACConfig, init_sac, policy_action, policy_actions_mixed, sac_update_block

Metrics = dict[str, jax.Array]


@struct.dataclass
class Clock:
    """Schedule state shared by every run (never vmapped). All [] arrays."""

    iteration: jax.Array  # int32, iterations completed
    env_steps: jax.Array  # int32, env steps per run so far (over its E envs)
    vae_phases: jax.Array  # int32, VAE phases run so far
    evaluations: jax.Array  # int32, evaluations run so far
    evaluation_owed: jax.Array  # bool, the last chunk's evaluation is still to run (overlap_evaluation)


@struct.dataclass
class RunState:
    """One (alpha, seed) run; shapes in the module docstring."""

    rng: jax.Array
    alpha: jax.Array
    env_state: Any
    eval_env_state: Any
    replay: replay_lib.ReplayBuffer
    skew: SkewCache
    model: Any
    sac: Any


@struct.dataclass
class LearnerCarry:
    """THE carry: runs with leading [A, S] axes, and the shared clock."""

    runs: RunState
    clock: Clock


class TrainOutputs(NamedTuple):
    """What `train_chunk` returns besides the carry.

    iteration_metrics: dict name -> [T, A, S] float32, one value per iteration and run.
    phase_flags: dict group -> [T] bool ("sac", "vae", "skew"): whether the metrics named
      `<group>_*` were measured in that iteration (other groups are always measured).
    clock: the Clock after the chunk.
    snapshot: PolicySnapshot [A, S] of the runs at the end of the chunk (what its
      evaluation, number clock.evaluations, evaluates).
    incoming_evaluation: with `overlap_evaluation`, dict name -> [A, S] float32: the
      evaluation of the policy the chunk started from (the previous chunk's, run inside this
      chunk's rollout), valid where `incoming_evaluated`; else {}.
    incoming_evaluated: [] bool, whether that evaluation was owed and ran (False: its
      values are to be ignored, and nothing of it was kept).
    """

    iteration_metrics: Metrics
    phase_flags: dict[str, jax.Array]
    clock: Clock
    snapshot: Any
    incoming_evaluation: Metrics
    incoming_evaluated: jax.Array


class ChunkOutputs(NamedTuple):
    """What one `run_chunk` (a chunk and its evaluation) returns besides the carry: the
    fields of `TrainOutputs`, and

    evaluation: dict name -> [A, S] float32, the evaluation at the end of the chunk, or
      None when `evaluated` is False.
    clock: the Clock after the chunk and its evaluation (which counts in clock.evaluations).
    evaluated: bool, False during the pre-collection (no evaluation ran); the snapshot's
      evaluation is number clock.evaluations - 1 when True.
    """

    iteration_metrics: Metrics
    phase_flags: dict[str, jax.Array]
    evaluation: Metrics | None
    evaluated: bool
    clock: Clock
    snapshot: Any


PHASES = ("rollout", "sac", "vae", "refresh", "density", "evaluate")


class LearnerSpec(NamedTuple):
    """Everything static the phases close over (hashable config objects, arrays of the
    evaluation goal set, and `skewed_rows`: the alpha indices with alpha != 0)."""

    config: LearnerConfig
    env: Any
    model: ObservationModel
    sac_config: SACConfig
    replay_config: replay_lib.ReplayConfig
    eval_goals: Goal
    eval_goal_sampler: Callable[[jax.Array], Goal] | None
    skewed_rows: tuple[int, ...]
    buffer_metrics: Callable[[jax.Array, jax.Array], Metrics] | None
    devices: tuple | None = None  # more than one: the runs are sharded over them (`skewfit_jax.sharding`)


def run_mesh_of(spec: LearnerSpec, carry: LearnerCarry):
    """The device mesh of the carry's runs, or None on one device."""
    if spec.devices is None or len(spec.devices) < 2:
        return None
    num_alphas, num_seeds = carry.runs.alpha.shape
    return sharding.run_mesh(num_alphas, num_seeds, spec.devices)


def named(name: str, fn: Callable) -> Callable:
    """fn under `name`: the name jit gives its program (compile logs, profiles, HLO dumps)."""
    fn.__name__ = fn.__qualname__ = name
    return fn


def keeping_layout(spec: LearnerSpec, step: Callable, name: str) -> Callable:
    """step (carry -> (carry, outputs)) whose returned carry keeps the runs' device layout
    (`sharding.constrain_carry`; nothing on one device): applied once, at the jit boundary.
    `name`: the jitted program's name."""
    def constrained(carry):
        carry, outputs = step(carry)
        return sharding.constrain_carry(carry, run_mesh_of(spec, carry)), outputs

    return named(name, constrained)


class Trainer(NamedTuple):
    spec: LearnerSpec  # the static settings the phases close over (module-level functions take it)
    config: LearnerConfig
    model: ObservationModel
    sac_config: SACConfig
    replay_config: replay_lib.ReplayConfig
    alphas: tuple[float, ...]
    init: Callable  # (rng, num_seeds) -> LearnerCarry   (jitted; num_seeds static), placed
    place: Callable  # carry -> carry on the trainer's devices (a restored checkpoint)
    train_chunk: Callable  # carry -> (carry, TrainOutputs)      (jitted, donates carry)
    evaluate: Callable  # carry -> (carry, evaluation [A, S])    (jitted, donates carry)
    run_chunk: Callable  # carry -> (carry, ChunkOutputs): train_chunk, then evaluate when due
    sample_goal_observations: Callable  # (carry, rng, n) -> [A, S, n, *O]  (jitted; n static)
    phases: dict  # name -> carry -> (carry, metrics [A, S]); one phase alone (jitted, for profiling)
    snapshot_like: Callable  # num_seeds -> PolicySnapshot of shape structs [A, S] (a restore target)
    evaluate_snapshots: Callable  # (snapshots, evaluation_index, record) -> see evaluate_snapshots (jitted)
    run_policy: Callable  # (snapshots, keys [n], goals [n], record) -> see run_policy (jitted)


# ----------------------------------------------------------------------------- schedule


def vae_batches_due(schedule, max_epoch_ends: int, env_steps_before, env_steps_after, epochs_start: int = 0):
    """VAE batches due for the epochs ending in (env_steps_before, env_steps_after]. [] int32.

    Epoch n (1-based) ends at `epochs_start + n · epoch_env_steps` (epochs_start: the
    pre-collection). Array version of `VAESchedule.batches_at_epoch_end`, summed over at
    most `max_epoch_ends` (static) epoch ends."""
    period = schedule.epoch_env_steps
    first_epoch = (env_steps_before - epochs_start) // period + 1
    total = jnp.zeros((), jnp.int32)
    for offset in range(max_epoch_ends):
        epoch = first_epoch + offset
        if schedule.slow_after_epoch is None:
            trains = jnp.ones((), bool)
        else:
            trains = ((epoch <= schedule.slow_after_epoch)
                      | ((epoch - schedule.slow_epoch_phase) % schedule.slow_every_epochs == 0))
        batches = jnp.where(epoch <= schedule.mle_epochs, schedule.mle_batches,
                            jnp.where(trains, schedule.skew_batches, 0))
        ends_in_range = (epoch >= 1) & (epochs_start + epoch * period <= env_steps_after)
        total = total + jnp.where(ends_in_range, batches, 0).astype(jnp.int32)
    return total


def batches_due(spec: LearnerSpec, clock: Clock) -> jax.Array:
    """[] int32 VAE batches at the end of the iteration that starts at `clock`."""
    config = spec.config
    return vae_batches_due(config.vae_schedule, config.max_epoch_ends_per_iteration, clock.env_steps,
                           clock.env_steps + config.env_steps_per_iteration, config.pre_collection_env_steps)


def phase_flags(spec: LearnerSpec, clock: Clock) -> dict[str, jax.Array]:
    """Which phases the iteration starting at `clock` runs: [] bools "sac", "vae", "skew"."""
    config = spec.config
    steps_after = clock.env_steps + config.env_steps_per_iteration
    vae = batches_due(spec, clock) > 0
    sac = (steps_after >= config.min_env_steps_before_training) & (steps_after > config.pre_collection_env_steps)
    return {"sac": sac, "vae": vae, "skew": vae & (steps_after >= config.skew_start_env_steps)}


def advance_clock(spec: LearnerSpec, clock: Clock) -> Clock:
    flags = phase_flags(spec, clock)
    return clock.replace(
        iteration=clock.iteration + 1,
        env_steps=clock.env_steps + spec.config.env_steps_per_iteration,
        vae_phases=clock.vae_phases + flags["vae"].astype(jnp.int32),
    )


@functools.lru_cache(maxsize=64)
def _jit_memoised(fn: Callable) -> Callable:
    return jax.jit(fn)


def traced_once(fn: Callable) -> Callable:
    """`jax.jit(fn)`, memoised on fn (two bound methods of one object are equal): every use
    of an env's step or episode start in the chunk, exploration and evaluation alike, shares
    one trace of it (a vmapped use batches that trace instead of tracing MJX again). An env
    that is not hashable (a dataclass with eq and no hash) gets a fresh jit per use: the
    same program, traced once per use as before."""
    try:
        hash(fn)
    except TypeError:
        return jax.jit(fn)
    return _jit_memoised(fn)


def _zeros_of(shapes):
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def _phase_if(name: str, pred, phase, state, *args):
    """`lax.cond(pred, phase, skip, state, *args)` for phase(state, *args) -> (state, metrics),
    where skip keeps the state and gives zero metrics of phase's structure. `name` names the
    phase's program (`jit(name)` in the HLO's op names, so profiles and
    `experiments.program_census` attribute its operations).

    The phase is traced once: it is wrapped in `jax.jit`, whose trace cache serves both the
    shape query for skip's zeros and the branch itself (a plain `jax.eval_shape` would trace
    the whole phase a second time, which made up about half of the chunk's tracing).
    """
    phase = jax.jit(named(name, phase))
    metric_shapes = jax.eval_shape(phase, state, *args)[1]
    return jax.lax.cond(pred, phase, lambda s, *_: (s, _zeros_of(metric_shapes)), state, *args)


# ----------------------------------------------------------------------------- 1. rollout


class EvaluationLanes(NamedTuple):
    """Evaluation episodes that run beside an exploration episode (`overlap_evaluation`), L of
    them: leading [L] (or [P, L] for the P episodes of a rollout)."""

    env_state: Any  # GoalEnvState: the envs they start from
    goals: Goal  # their goals
    z_goal: jax.Array  # [L, Z] the goals' latents


def _concat_envs(first, second):
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0), first, second)


def _env_rows(tree, rows: slice):
    return jax.tree.map(lambda leaf: leaf[rows], tree)


def run_episode(spec: LearnerSpec, run: RunState, clock: Clock, rng,
                lanes: EvaluationLanes | None = None) -> tuple[RunState, Metrics, tuple | None]:
    """One episode of every exploration env; metrics: the env's metrics at its last step
    (mean over envs) and the final latent distance to the goal.

    With `lanes` ([L] leading), L evaluation episodes run in the same batched steps: the E
    exploration envs and the L evaluation envs are one [E + L] batch for the encoder, the
    policy network (stochastic actions for the first E rows, deterministic for the others)
    and the env step, so the evaluation adds work but not sequential steps. Returns
    (run, metrics, None) or (run, metrics, (the L envs' final states, per-episode metrics
    [L] as `evaluation_episode` reports them))."""
    config, model, env = spec.config, spec.model, spec.env
    num_envs, action_dim = config.num_envs, spec.replay_config.action_dim
    goal_key, step_key = jax.random.split(rng)
    goal_latents, goal_observations = exploration_goals(spec, run, clock, run.replay, goal_key, num_envs)
    # The env's own goal is irrelevant to the learner (it acts on latent goals): keep it.
    env_state, env_goals, policy_goals = run.env_state, run.env_state.goal, goal_latents
    if lanes is not None:
        env_state = _concat_envs(env_state, lanes.env_state)
        env_goals = _concat_envs(env_goals, lanes.goals)
        policy_goals = jnp.concatenate([goal_latents, lanes.z_goal], axis=0)
    env_state = jax.vmap(traced_once(env.begin_episode))(env_state, env_goals)
    explorers = slice(0, num_envs)

    def env_step(carry, inputs):
        env_state, buffer = carry
        t, key = inputs
        observations = env_state.obs  # [E (+ L), *O]
        z_obs = model.encode(run.model, observations)  # [E (+ L), Z]
        actions = policy_actions_mixed(run.sac.policy_params, z_obs, policy_goals, key, num_envs, spec.sac_config)
        buffer = replay_lib.add_step(buffer, observations[explorers], actions[explorers], z_obs[explorers],
                                     goal_latents, goal_observations, jnp.full((num_envs,), t == 0))
        return (jax.vmap(traced_once(env.step))(env_state, actions), buffer), None

    (env_state, buffer), _ = jax.lax.scan(
        env_step, (env_state, run.replay), (jnp.arange(config.episode_length),
                                            jax.random.split(step_key, config.episode_length)))
    z_final_all = model.encode(run.model, env_state.obs)
    final_observations, z_final = env_state.obs[explorers], z_final_all[explorers]
    buffer = replay_lib.add_step(buffer, final_observations, jnp.zeros((num_envs, action_dim), jnp.float32),
                                 z_final, goal_latents, goal_observations, jnp.zeros((num_envs,), bool))
    metrics = {f"exploration_final_{name}": jnp.mean(value[explorers].astype(jnp.float32))
               for name, value in env_state.metrics.items()}
    metrics["exploration_final_latent_distance"] = jnp.mean(jnp.linalg.norm(z_final - goal_latents, axis=-1))
    evaluated = None
    if lanes is not None:
        evaluators = slice(num_envs, None)
        eval_metrics = {f"final_{name}": value[evaluators].astype(jnp.float32)
                        for name, value in env_state.metrics.items()}
        eval_metrics["final_latent_distance"] = jnp.linalg.norm(z_final_all[evaluators] - lanes.z_goal, axis=-1)
        evaluated = (_env_rows(env_state, evaluators), eval_metrics)
    return run.replace(env_state=_env_rows(env_state, explorers), replay=buffer), metrics, evaluated


def rollout(spec: LearnerSpec, run: RunState, clock: Clock, rng,
            evaluation: EvaluationLanes | None = None) -> tuple[RunState, Metrics, tuple | None]:
    """`episodes_per_iteration` episodes; metrics averaged over them, plus the episode count.

    evaluation ([num_eval_envs] leading, `overlap_evaluation`): the evaluation episodes, run
    beside the P exploration episodes, episodes [p·L, (p + 1)·L) beside episode p (L =
    `eval_episodes_per_rollout_episode`). Returns (run, metrics, None) or (run, metrics,
    (the evaluation envs' final states [num_eval_envs], per-episode metrics [num_eval_envs]))."""
    config = spec.config
    episodes, per_episode = config.episodes_per_iteration, config.eval_episodes_per_rollout_episode
    keys = jax.random.split(rng, episodes)
    lanes = jax.tree.map(lambda leaf: leaf.reshape((episodes, per_episode) + leaf.shape[1:]), evaluation)  # or None

    def one_episode(r, key_and_lanes):
        r, metrics, lane_results = run_episode(spec, r, clock, *key_and_lanes)
        return r, (metrics, lane_results)

    run, (metrics, lane_results) = jax.lax.scan(one_episode, run, (keys, lanes))
    evaluated = jax.tree.map(lambda leaf: leaf.reshape((config.num_eval_envs,) + leaf.shape[2:]),
                             lane_results)  # [P, L] -> [n], or None
    metrics = {name: jnp.mean(value) for name, value in metrics.items()}
    metrics["exploration_episodes"] = jnp.asarray(spec.config.num_envs * spec.config.episodes_per_iteration,
                                                  jnp.float32)
    return run, metrics, evaluated


# ----------------------------------------------------------------------------- 2. SAC


def sac_phase(spec: LearnerSpec, run: RunState, clock: Clock, rng) -> tuple[RunState, Metrics]:
    config = spec.config
    sampler = relabel_goal_sampler(spec, run, clock)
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


# ----------------------------------------------------------------------------- 3. VAE


def train_vae(spec: LearnerSpec, run: RunState, clock: Clock, rng, num_batches) -> tuple[RunState, Metrics]:
    """`num_batches` Adam steps on batches from the goal-sampling distribution, then the
    latent refresh of every written slot and every stored episode goal."""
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

    train_step = jax.jit(model.train_step)  # one trace for the shape query and the loop body

    def train_batch(i, carry):
        model_state, sums = carry
        model_state, metrics = train_step(model_state, observations[batch_indices[i]], batch_keys[i, 1])
        return model_state, jax.tree.map(jnp.add, sums, metrics)

    metric_sums = _zeros_of(jax.eval_shape(train_step, model_state, observations[:config.vae_batch_size], rng)[1])
    model_state, metric_sums = jax.lax.fori_loop(0, num_batches, train_batch, (model_state, metric_sums))
    metrics = {name if name.startswith("vae_") else f"vae_{name}": value / jnp.maximum(num_batches, 1)
               for name, value in metric_sums.items()}
    metrics["vae_batches"] = num_batches.astype(jnp.float32)
    return refresh_run_latents(spec, run.replace(model=model_state)), metrics


def refresh_run_latents(spec: LearnerSpec, run: RunState) -> RunState:
    buffer = replay_lib.refresh_latents(run.replay, lambda obs: spec.model.encode(run.model, obs),
                                        spec.config.encode_chunk_size)
    return run.replace(replay=buffer)


# ----------------------------------------------------------------------------- iteration


def over_runs(fn):
    """fn(run, clock) vmapped over the [A, S] run axes with the clock shared."""
    return jax.vmap(jax.vmap(fn, in_axes=(0, None)), in_axes=(0, None))


def incoming_evaluation_lanes(spec: LearnerSpec, run: RunState, clock: Clock) -> EvaluationLanes:
    """The evaluation `evaluate_run` would run now (number clock.evaluations of the policy the
    run holds), as lanes ([num_eval_envs]) for the rollout (`overlap_evaluation`)."""
    goals = evaluation_goals(spec, run.rng, clock.evaluations)
    return EvaluationLanes(env_state=run.eval_env_state, goals=goals,
                           z_goal=spec.model.encode(inference_model_state(run.model), goals.image))


def iterate_run(spec: LearnerSpec, run: RunState, clock: Clock) -> tuple[RunState, Metrics, Metrics]:
    """Rollout, SAC (if due) and VAE + latent refresh (if due) of one run. With
    `overlap_evaluation` the rollout also runs the evaluation of the policy the run starts
    with, kept when `clock.evaluation_owed`; the third result is that evaluation's report
    (`evaluate_run`'s; {} without overlap_evaluation)."""
    evaluation, report = None, {}
    if spec.config.overlap_evaluation:
        evaluation = incoming_evaluation_lanes(spec, run, clock)
        report = _buffer_metrics(spec, run)  # of the buffer the evaluated policy was trained on
    rng, rollout_key, sac_key, vae_key = jax.random.split(run.rng, 4)
    with jax.named_scope("rollout"):
        run, rollout_metrics, evaluated = rollout(spec, run.replace(rng=rng), clock, rollout_key, evaluation)
    if evaluated is not None:
        final_env_state, per_episode = evaluated
        kept = jax.tree.map(lambda new, old: jnp.where(clock.evaluation_owed, new, old),
                            final_env_state, run.eval_env_state)
        run = run.replace(eval_env_state=kept)
        report = {**{name: jnp.mean(value) for name, value in per_episode.items()}, **report}
    flags = phase_flags(spec, clock)

    run, sac_metrics = _phase_if("sac", flags["sac"], lambda r, c, k: sac_phase(spec, r, c, k), run, clock, sac_key)
    run, vae_metrics = _phase_if("vae", flags["vae"], lambda r, c, k, n: train_vae(spec, r, c, k, n),
                                 run, clock, vae_key, batches_due(spec, clock))
    return run, {**rollout_metrics, **sac_metrics, **vae_metrics}, report


def iterate_all(spec: LearnerSpec, carry: LearnerCarry) -> tuple[LearnerCarry, tuple[Metrics, dict, Metrics]]:
    """One iteration of every run, then the skew refresh of the skewed runs (if due). The
    third output: the evaluation `iterate_run` ran ([A, S] per metric; {} without
    overlap_evaluation), counted in the clock when it was owed."""
    runs, metrics, evaluation = over_runs(lambda run, clock: iterate_run(spec, run, clock))(carry.runs, carry.clock)
    flags = phase_flags(spec, carry.clock)

    runs, skew_metrics = _phase_if("skew_refresh", flags["skew"], lambda r: skew_refresh(spec, r), runs)
    # After a VAE phase the cached weights are p̂^alpha exactly when that phase's refresh skewed.
    ready = jnp.where(flags["vae"], flags["skew"], runs.skew.ready)
    runs = runs.replace(skew=runs.skew.replace(ready=ready))
    clock = advance_clock(spec, carry.clock)
    if spec.config.overlap_evaluation:  # the evaluation that ran, and the one this iteration's end owes
        clock = clock.replace(evaluations=clock.evaluations + carry.clock.evaluation_owed.astype(jnp.int32),
                              evaluation_owed=jnp.asarray(evaluation_due(spec.config, clock.env_steps)))
    return LearnerCarry(runs=runs, clock=clock), ({**metrics, **skew_metrics}, flags, evaluation)


# ----------------------------------------------------------------------------- evaluation


@struct.dataclass
class PolicySnapshot:
    """What one run's evaluation reads, taken just before it runs ([A, S] leading axes in
    `ChunkOutputs.snapshot`): enough to repeat that evaluation exactly or to run the policy
    elsewhere (`experiments.evaluate`), megabytes instead of the full carry.

    model:            the observation model's state without its optimiser state
    policy_params:    the SAC policy's parameters
    rng:              the run's key (the evaluation goals are drawn from it)
    start_env_state:  the env states the evaluation begins from (leading [num_eval_envs],
                      or [E] when it runs on the exploration envs)
    """

    model: Any
    policy_params: Any
    rng: jax.Array
    start_env_state: Any


def inference_model_state(model_state):
    """The model state without what only training reads (an `opt_state` field)."""
    return model_state.replace(opt_state=None) if hasattr(model_state, "opt_state") else model_state


def policy_snapshot(spec: LearnerSpec, run: RunState) -> PolicySnapshot:
    start = run.env_state if spec.config.eval_on_exploration_envs else run.eval_env_state
    return PolicySnapshot(model=inference_model_state(run.model), policy_params=run.sac.policy_params, rng=run.rng,
                          start_env_state=start)


def evaluation_goals(spec: LearnerSpec, rng: jax.Array, evaluation_index) -> Goal:
    """Goal leaves [num_eval_envs, ...] of evaluation number `evaluation_index` (0, 1, ...)
    of the run whose key is rng (`eval_goal_order`)."""
    config = spec.config
    count = config.num_eval_envs
    key = jax.random.fold_in(jax.random.fold_in(rng, 7), evaluation_index)
    if config.eval_goal_order == "fresh":
        return jax.vmap(spec.eval_goal_sampler)(jax.random.split(key, count))
    num_goals = spec.eval_goals.image.shape[0]
    if config.eval_goal_order == "sample":
        goal_ids = jax.random.randint(key, (count,), 0, num_goals)
    else:
        goal_ids = (evaluation_index * count + jnp.arange(count)) % num_goals
    return index_goal(spec.eval_goals, goal_ids)


def evaluation_episode(spec: LearnerSpec, model_state, policy_params, env_state, goals: Goal, record: bool = False):
    """One deterministic episode of each env of env_state towards goals (leaves [n, ...]).
    Returns (final env_state, metrics dict of [n], frames [n, H + 1, *O] of the observations
    from the episode's start to its end when `record`, else None)."""
    model, env = spec.model, spec.env
    z_goal = model.encode(model_state, goals.image)
    env_state = jax.vmap(traced_once(env.begin_episode))(env_state, goals)

    def env_step(env_state, _):
        z_obs = model.encode(model_state, env_state.obs)
        actions = policy_action(policy_params, z_obs, z_goal, None, True, spec.sac_config)
        next_state = jax.vmap(traced_once(env.step))(env_state, actions)
        return next_state, (next_state.obs if record else None)

    first_obs = env_state.obs
    env_state, observed = jax.lax.scan(env_step, env_state, None, length=spec.config.episode_length)
    metrics = {f"final_{name}": value.astype(jnp.float32) for name, value in env_state.metrics.items()}
    metrics["final_latent_distance"] = jnp.linalg.norm(model.encode(model_state, env_state.obs) - z_goal, axis=-1)
    frames = None
    if record:
        frames = jnp.swapaxes(jnp.concatenate([first_obs[None], observed], axis=0), 0, 1)
    return env_state, metrics, frames


def evaluate_policy(spec: LearnerSpec, snapshot: PolicySnapshot, evaluation_index, record: bool = False):
    """Evaluation number `evaluation_index` of one run, from its snapshot: (final env states,
    per-episode metrics dict of [num_eval_envs], frames [num_eval_envs, H + 1, *O] or None,
    goals). Episode i of the result went towards goal i of `evaluation_goals`."""
    config = spec.config
    goals = evaluation_goals(spec, snapshot.rng, evaluation_index)
    episode = lambda env_state, g: evaluation_episode(spec, snapshot.model, snapshot.policy_params,  # noqa: E731
                                                      env_state, g, record)
    if not config.eval_on_exploration_envs:
        env_state, metrics, frames = episode(snapshot.start_env_state, goals)
        return env_state, metrics, frames, goals
    # On the exploration envs: num_eval_rounds rounds of E episodes, one after another.
    rounds = jax.tree.map(lambda leaf: leaf.reshape((config.num_eval_rounds, config.num_envs) + leaf.shape[1:]), goals)

    def one_round(env_state, round_goals):
        env_state, metrics, frames = episode(env_state, round_goals)
        return env_state, (metrics, frames)

    env_state, (metrics, frames) = jax.lax.scan(one_round, snapshot.start_env_state, rounds)
    flatten = lambda leaf: leaf.reshape((-1,) + leaf.shape[2:])  # noqa: E731  [R, E, ...] -> [R * E, ...]
    return env_state, jax.tree.map(flatten, metrics), None if frames is None else flatten(frames), goals


def _buffer_metrics(spec: LearnerSpec, run: RunState) -> Metrics:
    """`buffer_metrics` of the run's buffer as `buffer_<name>` ({} without them)."""
    if spec.buffer_metrics is None:
        return {}
    written = replay_lib.written_mask(run.replay).reshape(-1)
    extra = spec.buffer_metrics(replay_lib.flat_frames(run.replay), written)
    return {f"buffer_{name}": value for name, value in extra.items()}


def evaluate_run(spec: LearnerSpec, run: RunState, clock: Clock) -> tuple[RunState, Metrics]:
    env_state, metrics, _, _ = evaluate_policy(spec, policy_snapshot(spec, run), clock.evaluations)
    if spec.config.eval_on_exploration_envs:
        run = run.replace(env_state=env_state)
    else:
        run = run.replace(eval_env_state=env_state)
    metrics = {name: jnp.mean(value) for name, value in metrics.items()}
    return run, {**metrics, **_buffer_metrics(spec, run)}


def evaluate_snapshots(spec: LearnerSpec, snapshots: PolicySnapshot, evaluation_index, record: bool):
    """`evaluate_policy` for every run of snapshots ([A, S]): (means dict of [A, S] as the
    run's evaluation reports them, per-episode metrics [A, S, n], frames [A, S, n, H + 1, *O]
    or None, goal observations [A, S, n, *O])."""
    def one(snapshot):
        _, metrics, frames, goals = evaluate_policy(spec, snapshot, evaluation_index, record)
        return {name: jnp.mean(value) for name, value in metrics.items()}, metrics, frames, goals.image

    return over_runs(lambda snapshot, _: one(snapshot))(snapshots, None)


def run_policy(spec: LearnerSpec, snapshots: PolicySnapshot, keys, goals: Goal, record: bool):
    """Episodes of every run's policy from FRESH envs (keys [n]) towards goals (leaves [n, ...],
    the same for every run): (per-episode metrics [A, S, n], frames [A, S, n, H + 1, *O] or None)."""
    def one(snapshot):
        env_state = jax.vmap(spec.env.reset)(keys)
        _, metrics, frames = evaluation_episode(spec, snapshot.model, snapshot.policy_params, env_state, goals, record)
        return metrics, frames

    return over_runs(lambda snapshot, _: one(snapshot))(snapshots, None)


def evaluate_all(spec: LearnerSpec, carry: LearnerCarry) -> tuple[LearnerCarry, Metrics]:
    """The evaluation of every run's policy as it is now (number clock.evaluations); it
    settles an owed one (`overlap_evaluation`)."""
    runs, metrics = over_runs(lambda run, clock: evaluate_run(spec, run, clock))(carry.runs, carry.clock)
    clock = carry.clock.replace(evaluations=carry.clock.evaluations + 1, evaluation_owed=jnp.zeros((), bool))
    return LearnerCarry(runs=runs, clock=clock), metrics


def train_chunk(spec: LearnerSpec, carry: LearnerCarry) -> tuple[LearnerCarry, TrainOutputs]:
    """`iterations_per_evaluation` iterations of every run (`lax.scan`; one iteration, and in
    its rollout the evaluation the previous chunk owes, with `overlap_evaluation`)."""
    evaluation_owed = carry.clock.evaluation_owed
    carry, (metrics, flags, evaluation) = jax.lax.scan(lambda c, _: iterate_all(spec, c), carry, None,
                                                       length=spec.config.iterations_per_evaluation)
    snapshot = over_runs(lambda run, _: policy_snapshot(spec, run))(carry.runs, carry.clock)
    evaluation = {name: value[0] for name, value in evaluation.items()}  # the first (only) iteration's
    return carry, TrainOutputs(iteration_metrics=metrics, phase_flags=flags, clock=carry.clock, snapshot=snapshot,
                               incoming_evaluation=evaluation,
                               incoming_evaluated=evaluation_owed)


def evaluation_due(config: LearnerConfig, env_steps):
    """Whether a chunk that ends at `env_steps` (an int, or a traced [] int32) is evaluated:
    not during the pre-collection."""
    return env_steps >= config.pre_collection_env_steps


def chunk_programs(trainer: "Trainer") -> dict[str, Callable]:
    """The jitted programs a chunk of training runs, by name, in the order `chunk_runner` runs
    them: {"train_chunk": ..., "evaluate": ...} (compile them together, e.g.
    `runtime.compile_programs`)."""
    return {"train_chunk": trainer.train_chunk, "evaluate": trainer.evaluate}


def chunk_runner(spec: LearnerSpec, train: Callable, evaluate: Callable) -> Callable:
    """carry -> (carry, ChunkOutputs): `train` (a chunk: carry -> (carry, TrainOutputs)), then
    `evaluate` (carry -> (carry, evaluation)) when `evaluation_due`. train and evaluate are
    the trainer's jitted programs or their compiled forms; the due check reads the chunk's
    clock (it waits for the chunk to finish)."""
    def run(carry: LearnerCarry) -> tuple[LearnerCarry, ChunkOutputs]:
        carry, out = train(carry)
        evaluation = None
        if evaluation_due(spec.config, int(out.clock.env_steps)):  # settles what the chunk owes (overlap_evaluation)
            carry, evaluation = evaluate(carry)
        return carry, _finished_chunk(out, evaluation)

    return run


def _finished_chunk(out: TrainOutputs, evaluation: Metrics | None) -> ChunkOutputs:
    """A chunk's `ChunkOutputs` from its `TrainOutputs` and its evaluation (None: none ran)."""
    clock = out.clock
    if evaluation is not None:
        clock = clock.replace(evaluations=clock.evaluations + 1, evaluation_owed=jnp.zeros((), bool))
    return ChunkOutputs(iteration_metrics=out.iteration_metrics, phase_flags=out.phase_flags, evaluation=evaluation,
                        evaluated=evaluation is not None, clock=clock, snapshot=out.snapshot)


class ChunkPipeline:
    """Chunks one after another, each handed over once its evaluation is known:

        pipeline = ChunkPipeline(spec, train, evaluate)   # the programs, jitted or compiled
        carry = pipeline.step(carry)       # a chunk; the chunks it finished join pipeline.finished
        carry = pipeline.settle(carry)     # before a checkpoint, and at the end
        outputs = pipeline.finished.pop(0)  # ChunkOutputs, oldest first, once reported

    Without `overlap_evaluation` a step is `chunk_runner`'s (the chunk, then its evaluation
    when due) and finishes that chunk. With it, a chunk's evaluation runs inside the next
    chunk's rollout, so a step finishes the previous chunk, evaluated in it (and its own
    chunk when that one is not evaluated: the pre-collection). The newest evaluated chunk
    stays pending until the next step or `settle`, which evaluates it with `evaluate`, a
    program of its own (the same result). Only a carry with nothing `pending` belongs in a
    checkpoint: a restored carry starts a new pipeline. A finished chunk joins `finished`
    before its step returns, so a signal that stops the caller between the two loses none.
    """

    def __init__(self, spec: LearnerSpec, train: Callable, evaluate: Callable):
        self._spec, self._train, self._evaluate = spec, train, evaluate
        self._pending: TrainOutputs | None = None  # the chunk whose evaluation is owed
        self.finished: list[ChunkOutputs] = []

    @property
    def pending(self) -> bool:
        """Whether a chunk waits for its evaluation (the carry owes it)."""
        return self._pending is not None

    def step(self, carry: LearnerCarry) -> LearnerCarry:
        config = self._spec.config
        if not config.overlap_evaluation:
            carry, outputs = chunk_runner(self._spec, self._train, self._evaluate)(carry)
            self.finished.append(outputs)
            return carry
        if self._pending is None and bool(carry.clock.evaluation_owed):
            raise ValueError("the carry owes an evaluation of a chunk this pipeline did not run: settle it with "
                             "the pipeline that ran that chunk (a checkpoint holds only settled carries)")
        carry, out = self._train(carry)
        if self._pending is not None:
            if not bool(out.incoming_evaluated):
                raise RuntimeError("the chunk did not run the evaluation the previous chunk owes")
            self.finished.append(_finished_chunk(self._pending, out.incoming_evaluation))
            self._pending = None
        if evaluation_due(config, int(out.clock.env_steps)):
            self._pending = out
        else:
            self.finished.append(_finished_chunk(out, None))
        return carry

    def settle(self, carry: LearnerCarry) -> LearnerCarry:
        """Run the pending chunk's evaluation now, on its own, and finish that chunk."""
        if self._pending is not None:
            carry, evaluation = self._evaluate(carry)
            self.finished.append(_finished_chunk(self._pending, evaluation))
            self._pending = None
        return carry


# ----------------------------------------------------------------------------- init


def init_run(spec: LearnerSpec, rng, alpha) -> RunState:
    config, env, model = spec.config, spec.env, spec.model
    env_key, eval_key, model_key, sac_key, run_key = jax.random.split(rng, 5)
    model_state = model.init(model_key)
    eval_env_state = (None if config.eval_on_exploration_envs
                      else jax.vmap(env.reset)(jax.random.split(eval_key, config.num_eval_envs)))
    latent_dim = model.latent_dim
    return RunState(
        rng=run_key,
        alpha=jnp.asarray(alpha, jnp.float32),
        env_state=jax.vmap(env.reset)(jax.random.split(env_key, config.num_envs)),
        eval_env_state=eval_env_state,
        replay=replay_lib.init_replay_buffer(spec.replay_config),
        skew=SkewCache.empty(config.replay_capacity),
        model=model_state,
        sac=init_sac(sac_key, latent_dim, latent_dim, spec.replay_config.action_dim, spec.sac_config),
    )


def init_grid(spec: LearnerSpec, rng, alphas, num_seeds: int) -> LearnerCarry:
    seed_keys = jax.random.split(rng, num_seeds)  # seed s: the same key for every alpha
    runs = jax.vmap(lambda alpha: jax.vmap(lambda key: init_run(spec, key, alpha))(seed_keys))(alphas)
    zero = jnp.zeros((), jnp.int32)
    clock = Clock(iteration=zero, env_steps=zero, vae_phases=zero, evaluations=zero,
                  evaluation_owed=jnp.zeros((), bool))
    return LearnerCarry(runs=runs, clock=clock)


def _validate_alphas(alphas) -> np.ndarray:
    values = np.asarray(alphas, np.float32).reshape(-1)
    if values.size < 1:
        raise ValueError("alphas must hold at least one value")
    skew.validate_alpha(values)
    if len(set(values.tolist())) != values.size:
        raise ValueError(f"alphas={values.tolist()} has duplicates")
    return values


# ----------------------------------------------------------------------------- the trainer


def make_train(
    config: LearnerConfig,
    env,
    model: ObservationModel,
    sac_config: SACConfig,
    eval_goals: Goal,
    alphas,
    buffer_metrics: Callable[[jax.Array, jax.Array], Metrics] | None = None,
    eval_goal_sampler: Callable[[jax.Array], Goal] | None = None,
    devices=None,
) -> Trainer:
    """Build the learner's pure functions for one static configuration.

    env: a GoalEnv-compatible environment (`envs_mjx.base.GoalEnv` or
      `envs_mjx.pointmass_env.PointMassEnv`) whose `state.obs` is the observation the
      model encodes.
    eval_goals: `Goal` with leaves [G, ...]: the evaluation goal set (sim states + obs).
    alphas: the skew exponents of the runs' alpha axis, in order (static: the density pass
      runs for the alpha != 0 rows only).
    buffer_metrics: optional (observations [N, *O], written [N] bool) -> dict of [],
      evaluated on each run's buffer at every evaluation (e.g. the point-mass state entropy).
    eval_goal_sampler: rng -> Goal, needed by `eval_goal_order="fresh"`.
    devices: the devices the runs are sharded over (default: one, `jax.devices()[0]`); the
      A x S runs must split over them as a grid (`sharding.grid_shape`).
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
    if config.eval_goal_order == "fresh" and eval_goal_sampler is None:
        raise ValueError("LearnerConfig.eval_goal_order='fresh' needs make_train(..., eval_goal_sampler=rng -> Goal)")
    alpha_values = _validate_alphas(alphas)

    spec = LearnerSpec(
        config=config, env=env, model=model, sac_config=sac_config,
        replay_config=config.replay_config(int(env.action_size), model.latent_dim, model.observation_shape,
                                           model.observation_dtype),
        eval_goals=eval_goals, eval_goal_sampler=eval_goal_sampler,
        skewed_rows=tuple(int(i) for i in np.flatnonzero(alpha_values != 0.0)),
        buffer_metrics=buffer_metrics, devices=None if devices is None else tuple(devices))

    init_grid_jit = jax.jit(named("init", lambda rng, alphas, num_seeds: init_grid(spec, rng, alphas, num_seeds)),
                            static_argnums=2)

    def init(rng, num_seeds: int) -> LearnerCarry:
        if not isinstance(num_seeds, int) or isinstance(num_seeds, bool) or num_seeds < 1:
            raise ValueError(f"num_seeds={num_seeds!r} must be an int >= 1")
        return place(init_grid_jit(rng, jnp.asarray(alpha_values), num_seeds))

    def place(carry: LearnerCarry) -> LearnerCarry:
        """The carry on the trainer's devices: committed to one device, as a restored
        checkpoint is (jit's cache keys on committedness, so a fresh and a restored carry
        share one compiled program), or sharded over several."""
        mesh = run_mesh_of(spec, carry)
        return jax.device_put(carry, jax.devices()[0]) if mesh is None else sharding.place_carry(carry, mesh)

    def sample_goal_observations(carry: LearnerCarry, rng, n: int):
        return over_runs(lambda run, _: model.sample_goal_observations(run.model, rng, n))(carry.runs, carry.clock)

    train_jit = jax.jit(keeping_layout(spec, lambda carry: train_chunk(spec, carry), "train_chunk"), donate_argnums=0)
    evaluate_jit = jax.jit(keeping_layout(spec, lambda carry: evaluate_all(spec, carry), "evaluate"), donate_argnums=0)
    return Trainer(
        spec=spec, config=config, model=model, sac_config=sac_config, replay_config=spec.replay_config,
        alphas=tuple(float(a) for a in alpha_values), init=init, place=place,
        train_chunk=train_jit, evaluate=evaluate_jit, run_chunk=chunk_runner(spec, train_jit, evaluate_jit),
        sample_goal_observations=jax.jit(sample_goal_observations, static_argnums=2),
        phases={name: phase_alone(spec, name) for name in PHASES},
        snapshot_like=lambda num_seeds: jax.eval_shape(
            lambda rng: over_runs(lambda run, _: policy_snapshot(spec, run))(
                init_grid(spec, rng, jnp.asarray(alpha_values), num_seeds).runs, None), jax.random.PRNGKey(0)),
        evaluate_snapshots=jax.jit(named("evaluate_snapshots", lambda snapshots, index, record: evaluate_snapshots(
            spec, snapshots, index, record)), static_argnums=2),
        run_policy=jax.jit(named("run_policy", lambda snapshots, keys, goals, record: run_policy(
            spec, snapshots, keys, goals, record)), static_argnums=3),
    )


def phase_alone(spec: LearnerSpec, name: str):
    """One phase of an iteration for every run, outside the schedule, for profiling
    (`experiments.bench_learner --phases`): "rollout" (E envs × episodes × H steps and
    the replay writes), "sac" (`sac_updates_per_iteration` updates), "vae" (`skew_batches`
    VAE batches and the latent refresh of every run, then the density pass and weights of
    the alpha != 0 runs), "refresh" (its last part: latent refresh, density pass and
    weights), "density" (the density pass and weights alone), "evaluate". The clock is not
    advanced and the runs' rng keys are not split, so repeated calls repeat the same work
    (timing only, not training)."""
    skew_batches = jnp.asarray(spec.config.vae_schedule.skew_batches, jnp.int32)
    per_run = {
        "rollout": lambda run, clock, key: rollout(spec, run, clock, key)[:2],
        "sac": lambda run, clock, key: sac_phase(spec, run, clock, key),
        "vae": lambda run, clock, key: train_vae(spec, run, clock, key, skew_batches),
        "refresh": lambda run, clock, key: (refresh_run_latents(spec, run), {}),
        "density": None,
        "evaluate": lambda run, clock, key: evaluate_run(spec, run, clock),
    }[name]
    with_skew = name in ("vae", "refresh", "density")

    def apply(carry: LearnerCarry):
        runs, metrics = carry.runs, {}
        if per_run is not None:
            runs, metrics = over_runs(lambda run, clock: per_run(run, clock, jax.random.fold_in(run.rng, 1)))(
                runs, carry.clock)
        if with_skew:
            runs, skew_metrics = skew_refresh(spec, runs)
            metrics = {**metrics, **skew_metrics}
        return carry.replace(runs=runs), metrics

    return jax.jit(named(f"phase_{name}", apply), donate_argnums=0)


def summarise_chunk(outputs: ChunkOutputs) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray] | None]:
    """Host-side reduction of a chunk: (train means [A, S] over the iterations in which each
    metric was measured — NaN if never —, evaluation [A, S] or None if none ran); numpy."""
    metrics = jax.device_get(outputs.iteration_metrics)
    flags = jax.device_get(outputs.phase_flags)
    train = {}
    for name, values in metrics.items():
        group = name.split("_", 1)[0]
        mask = np.asarray(flags[group], bool) if group in flags else np.ones(values.shape[0], bool)
        train[name] = values[mask].mean(axis=0) if mask.any() else np.full(values.shape[1:], np.nan, np.float32)
    if not outputs.evaluated:
        return train, None
    return train, {name: np.asarray(value) for name, value in jax.device_get(outputs.evaluation).items()}
