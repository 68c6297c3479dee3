"""Every episode a run's policy plays deterministically, in one program: its evaluations, the
untrained one, the final goal set's episodes and `experiments.evaluate`'s.

    PolicySnapshot      what one run's episodes read: the model without its optimiser state,
                        the policy's parameters, the run's key, the envs its evaluation starts from
    EpisodeRequest      which episodes: evaluation number `index` of each run (its own start envs,
                        its evaluation goals, `evaluation_goals`), or `fresh` envs reset from keys
                        fold_in(key, first_episode + i) towards given goals (the same for every run)
    Episodes            what they give, per run: final env states, per-episode metrics, their means,
                        the frames of every episode and the goals' observations
    evaluate_snapshots  the `evaluate` program: num_eval_envs episodes of every run ([A, S])

An evaluation (end of every chunk after the pre-collection): `num_eval_envs` episodes with the
DETERMINISTIC policy on goals of the evaluation set (goal images encoded by the current
encoder) in the configured order (`eval_goal_order`), on envs of their own or on the
exploration envs (`eval_on_exploration_envs`: num_eval_rounds rounds of E episodes, one after
another). Reported: `final_<metric>` = the env's metrics at the last step, and
`final_latent_distance`, per episode and as means over them. One request shape serves every
use, so the env's step, the renderer and the policy are compiled once for all of them; the
frames are always kept (the observations are computed anyway), so a video needs no second run.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_mjx.base import Goal, index_goal
from skewfit_jax.learner.carry import LearnerSpec, Metrics, RunState, over_runs
from skewfit_jax.learner.schedule import traced_once
from skewfit_jax.sac import policy_action


@struct.dataclass
class PolicySnapshot:
    """What one run's episodes read, taken at the end of a chunk ([A, S] leading axes in
    `TrainOutputs.snapshot`): enough to repeat its evaluation exactly or to run the policy
    elsewhere (`experiments.evaluate`), megabytes instead of the full carry.

    model:            the observation model's state without its optimiser state
    policy_params:    the SAC policy's parameters (flax variables)
    rng:              the run's key (the evaluation goals are drawn from it)
    start_env_state:  the env states the evaluation begins from (leading [num_eval_envs],
                      or [E] when it runs on the exploration envs)
    """

    model: Any
    policy_params: Any
    rng: jax.Array
    start_env_state: Any


class EpisodeRequest(NamedTuple):
    """The episodes one `evaluate` call plays, num_eval_envs per run (the same for every run).

    index: [] int32, the evaluation number whose goals a run's own evaluation takes.
    fresh: [] bool, False: each run's evaluation number `index` from its snapshot's start envs
      towards its evaluation goals; True: fresh envs towards `goals`.
    key: [2] uint32, fresh episode i's env is reset with fold_in(key, first_episode + i).
    first_episode: [] int32.
    goals: Goal leaves [num_eval_envs, ...], the fresh episodes' goals (ignored unless fresh).
    """

    index: jax.Array
    fresh: jax.Array
    key: jax.Array
    first_episode: jax.Array
    goals: Goal


class Episodes(NamedTuple):
    """What `evaluate` returns, leading [A, S] axes; n = num_eval_envs.

    final_env_state: the envs after the episodes ([n], or [E] on the exploration envs): where
      the run's next evaluation (or exploration) continues from after its own evaluation.
    metrics: name -> [A, S, n] per episode; means: name -> [A, S] (the evaluation's row).
    frames: [A, S, n, H + 1, *O] every episode's observations from its start to its end.
    goal_observations: [A, S, n, *O].
    """

    final_env_state: Any
    metrics: Metrics
    means: Metrics
    frames: jax.Array
    goal_observations: jax.Array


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


def evaluation_episode(spec: LearnerSpec, model_state, policy_params, env_state, goals: Goal):
    """One deterministic episode of each env of env_state towards goals (leaves [n, ...]).
    Returns (final env_state, metrics dict of [n], frames [n, H + 1, *O] of the observations
    from the episode's start to its end)."""
    model, env = spec.model, spec.env
    z_goal = model.encode(model_state, goals.image)
    env_state = jax.vmap(traced_once(env.begin_episode))(env_state, goals)

    def env_step(env_state, _):
        z_obs = model.encode(model_state, env_state.obs)
        actions = policy_action(policy_params, z_obs, z_goal, None, True, spec.sac_config)
        next_state = jax.vmap(traced_once(env.step))(env_state, actions)
        return next_state, next_state.obs

    first_obs = env_state.obs
    env_state, observed = jax.lax.scan(env_step, env_state, None, length=spec.config.episode_length)
    metrics = {f"final_{name}": value.astype(jnp.float32) for name, value in env_state.metrics.items()}
    metrics["final_latent_distance"] = jnp.linalg.norm(model.encode(model_state, env_state.obs) - z_goal, axis=-1)
    frames = jnp.swapaxes(jnp.concatenate([first_obs[None], observed], axis=0), 0, 1)
    return env_state, metrics, frames


def evaluate_snapshots(spec: LearnerSpec, snapshots: PolicySnapshot, request: EpisodeRequest) -> Episodes:
    """The `evaluate` program: num_eval_envs episodes of `request` for every run of snapshots
    ([A, S]). Episode i went towards goal i; on the exploration envs the episodes are
    num_eval_rounds rounds of E, each round starting where the last ended (a run's own
    evaluation) or from fresh envs (fresh). The choice between the two is made once for all
    runs, outside their vmap (an env outside JAX calls back to the host, and a callback
    cannot sit in a vmapped branch), and fresh envs are reset once and shared by the runs."""
    config, env = spec.config, spec.env
    count, rounds = config.num_eval_envs, config.num_eval_rounds
    num_alphas, num_seeds = snapshots.rng.shape[:2]
    every_run = lambda tree: jax.tree.map(  # noqa: E731  [...] -> [A, S, ...]
        lambda leaf: jnp.broadcast_to(leaf, (num_alphas, num_seeds) + leaf.shape), tree)
    goals = jax.lax.cond(request.fresh, lambda: every_run(request.goals), lambda: over_runs(
        lambda snapshot, _: evaluation_goals(spec, snapshot.rng, request.index))(snapshots, None))  # [A, S, n]
    keys = jax.vmap(lambda i: jax.random.fold_in(request.key, i))(request.first_episode + jnp.arange(count))
    per_round = count // rounds
    by_round = lambda leaf, axis: jnp.moveaxis(  # noqa: E731  [.., n, ...] -> [R, .., n / R, ...]
        leaf.reshape(leaf.shape[:axis] + (rounds, per_round) + leaf.shape[axis + 1:]), axis, 0)

    def one_round(env_state, round_inputs):  # env_state [A, S, n / R]
        round_goals, round_keys = round_inputs
        start = jax.lax.cond(request.fresh, lambda: every_run(jax.vmap(traced_once(env.reset))(round_keys)),
                             lambda: env_state)
        env_state, metrics, frames = over_runs(lambda run, _: evaluation_episode(
            spec, run["snapshot"].model, run["snapshot"].policy_params, run["start"], run["goals"]))(
            {"snapshot": snapshots, "start": start, "goals": round_goals}, None)
        return env_state, (metrics, frames)

    env_state, (metrics, frames) = jax.lax.scan(
        one_round, snapshots.start_env_state, (jax.tree.map(lambda leaf: by_round(leaf, 2), goals), by_round(keys, 0)))
    flatten = lambda leaf: jnp.moveaxis(leaf, 0, 2).reshape(  # noqa: E731  [R, A, S, n / R, ...] -> [A, S, n, ...]
        (num_alphas, num_seeds, count) + leaf.shape[4:])
    metrics = {name: flatten(value) for name, value in metrics.items()}
    return Episodes(final_env_state=env_state, metrics=metrics,
                    means={name: jnp.mean(value, axis=-1) for name, value in metrics.items()},
                    frames=flatten(frames), goal_observations=goals.image)


def own_evaluation(spec: LearnerSpec, index: int) -> EpisodeRequest:
    """The request of every run's evaluation number `index` (host numpy: no program runs)."""
    return EpisodeRequest(index=np.int32(index), fresh=np.bool_(False), key=np.zeros(2, np.uint32),
                          first_episode=np.int32(0), goals=_request_goal_shape(spec))


def fresh_episodes(spec: LearnerSpec, key, first_episode: int, goals: Goal) -> EpisodeRequest:
    """The request of fresh episodes first_episode … first_episode + n − 1 towards goals
    (leaves [n, ...], n = num_eval_envs), envs reset from fold_in(key, episode)."""
    return EpisodeRequest(index=np.int32(0), fresh=np.bool_(True), key=np.asarray(key, np.uint32),
                          first_episode=np.int32(first_episode), goals=goals)


def _request_goal_shape(spec: LearnerSpec) -> Goal:
    """Goal leaves [num_eval_envs, ...] of the evaluation set's shapes (host numpy zeros)."""
    count = spec.config.num_eval_envs
    return jax.tree.map(lambda leaf: np.zeros((count,) + tuple(leaf.shape[1:]), leaf.dtype), spec.eval_goals)
