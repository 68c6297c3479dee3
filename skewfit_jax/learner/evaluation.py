"""The evaluation of a run's policy, and the snapshot it reads.

Evaluation (end of every chunk after the pre-collection): `num_eval_envs` episodes with the
DETERMINISTIC policy on goals of the evaluation set (goal images encoded by the current
encoder) in the configured order (`eval_goal_order`), on envs of their own or on the
exploration envs (`eval_on_exploration_envs`). Reported: `final_<metric>` = mean over the
episodes of the env's metrics at the last step, and `final_latent_distance`. The same
episodes whether they run on their own (`evaluate_policy`) or beside the next chunk's
exploration episodes (`overlap_evaluation`, `run_episode`'s lanes).

`PolicySnapshot` is what one evaluation reads (enough to repeat it or to run the policy
elsewhere); `evaluate_all` is the `evaluate` program (every run), `evaluate_snapshots` and
`run_policy` run saved snapshots (`experiments.evaluate`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.base import Goal, index_goal
from skewfit_jax import replay as replay_lib
from skewfit_jax.learner.carry import Clock, LearnerCarry, LearnerSpec, Metrics, RunState, over_runs
from skewfit_jax.learner.schedule import traced_once
from skewfit_jax.sac import policy_action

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
