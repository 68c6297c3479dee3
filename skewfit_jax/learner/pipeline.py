"""From the phases to the trainer's programs, and how the host runs them chunk by chunk.

A chunk (`train_chunk`: `iterations_per_evaluation` iterations of every run in one
`lax.scan`), the chunk and its evaluation as the host runs them (`run_chunk`, the one way to
run a chunk), the first carry (`init_run`, `start_grid`), `make_train` (the `Trainer` of
jitted programs) and their compiled forms (`compile_chunk_programs`), fresh episodes of any
count (`play_fresh_episodes`), one phase alone for profiling (`phase_alone`) and the host-side
summary of a finished chunk (`summarise_chunk`).

The programs a run compiles: `init` (the first carry, the untrained policy's snapshot),
`train_chunk`, `evaluate` (every episode a policy plays: `skewfit_jax.learner.evaluation`) and
`sample_goal_observations` (the final goal samples).
"""

from __future__ import annotations

import concurrent.futures
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.base import Goal
from skewfit_jax import replay as replay_lib
from skewfit_jax import sharding, skew
from skewfit_jax.goal_distribution import SkewCache, skew_refresh
from skewfit_jax.learner.carry import (
    PHASES,
    ChunkOutputs,
    Clock,
    LearnerCarry,
    LearnerSpec,
    Metrics,
    RunState,
    TrainOutputs,
    keeping_layout,
    named,
    over_runs,
    run_mesh_of,
)
from skewfit_jax.learner.evaluation import (
    Episodes,
    PolicySnapshot,
    evaluate_snapshots,
    fresh_episodes,
    own_evaluation,
    policy_snapshot,
)
from skewfit_jax.learner.iteration import iterate_all, refresh_run_latents, rollout, sac_phase, train_vae
from skewfit_jax.learner.schedule import evaluation_due, evaluation_index, traced_once
from skewfit_jax.learner_config import LearnerConfig
from skewfit_jax.observation_models import ObservationModel
from skewfit_jax.sac import SACConfig, init_sac

# ----------------------------------------------------------------------------- a chunk


def buffer_metrics_of(spec: LearnerSpec, run: RunState) -> Metrics:
    """The task's `buffer_metrics` of the run's buffer as `buffer_<name>` ({} without them)."""
    if spec.buffer_metrics is None:
        return {}
    written = replay_lib.written_mask(run.replay).reshape(-1)
    extra = spec.buffer_metrics(replay_lib.flat_frames(run.replay), written)
    return {f"buffer_{name}": value for name, value in extra.items()}


def chunk_end(spec: LearnerSpec, carry: LearnerCarry) -> tuple[PolicySnapshot, Metrics]:
    """(the runs' snapshots [A, S], their buffer metrics [A, S]): what an evaluation of the
    carry as it is reads."""
    return over_runs(lambda run, _: (policy_snapshot(spec, run), buffer_metrics_of(spec, run)))(carry.runs,
                                                                                               carry.clock)


def train_chunk(spec: LearnerSpec, carry: LearnerCarry) -> tuple[LearnerCarry, TrainOutputs]:
    """`iterations_per_evaluation` iterations of every run (`lax.scan`)."""
    carry, (metrics, flags) = jax.lax.scan(lambda c, _: iterate_all(spec, c), carry, None,
                                           length=spec.config.iterations_per_evaluation)
    snapshot, buffer_metrics = chunk_end(spec, carry)
    return carry, TrainOutputs(iteration_metrics=metrics, phase_flags=flags, clock=carry.clock, snapshot=snapshot,
                               buffer_metrics=buffer_metrics)


def keep_evaluated_envs(spec: LearnerSpec, carry: LearnerCarry, final_env_state) -> LearnerCarry:
    """The carry whose evaluation envs (or exploration envs, `eval_on_exploration_envs`) are
    the states a run's own evaluation ended in ([A, S, n] leaves), on the carry's devices
    (host side: no program runs)."""
    field = "env_state" if spec.config.eval_on_exploration_envs else "eval_env_state"
    kept = jax.tree.map(lambda new, old: jax.device_put(new, old.sharding), final_env_state,
                        getattr(carry.runs, field))
    return carry.replace(runs=carry.runs.replace(**{field: kept}))


def evaluate_carry(trainer: Trainer, carry: LearnerCarry, snapshot: PolicySnapshot, buffer_metrics: Metrics,
                   env_steps: int) -> tuple[LearnerCarry, Episodes, Metrics]:
    """The evaluation at env step `env_steps` of the runs whose snapshot is given (the
    carry's, as `train_chunk` or `start` left it): (the carry continuing from the envs it
    ended in, its `Episodes`, its row: the episodes' means and the buffer metrics [A, S])."""
    index = evaluation_index(trainer.config, env_steps)
    episodes = trainer.evaluate(snapshot, own_evaluation(trainer.spec, index))
    carry = keep_evaluated_envs(trainer.spec, carry, episodes.final_env_state)
    return carry, episodes, {**episodes.means, **buffer_metrics}


def run_chunk(trainer: Trainer, carry: LearnerCarry) -> tuple[LearnerCarry, ChunkOutputs]:
    """A chunk (`trainer.train_chunk`), then its evaluation (`trainer.evaluate`) unless still
    pre-collecting (`evaluation_due`): the one way the host and the tests run a chunk."""
    start = time.perf_counter()
    carry, out = trainer.train_chunk(carry)
    env_steps = int(out.clock.env_steps)  # waits for the chunk
    trained = time.perf_counter()
    episodes = evaluation = index = None
    if evaluation_due(trainer.config, env_steps):
        carry, episodes, evaluation = evaluate_carry(trainer, carry, out.snapshot, out.buffer_metrics, env_steps)
        index = evaluation_index(trainer.config, env_steps)
        jax.block_until_ready(episodes.means)
    seconds = {"training": trained - start, "evaluation": time.perf_counter() - trained}
    return carry, ChunkOutputs(iteration_metrics=out.iteration_metrics, phase_flags=out.phase_flags,
                               clock=out.clock, snapshot=out.snapshot, buffer_metrics=out.buffer_metrics,
                               evaluated=episodes is not None, evaluation_index=index, evaluation=evaluation,
                               episodes=episodes, seconds=seconds)


def play_fresh_episodes(trainer: Trainer, snapshots: PolicySnapshot, goals: Goal, key) -> dict[str, np.ndarray]:
    """One episode per goal of `goals` (leaves [N, ...], the same for every run) of every
    run's deterministic policy, from fresh envs (episode i's reset with fold_in(key, i)), in
    calls of num_eval_envs episodes of the one `evaluate` program (the last one padded).
    Returns host arrays: per-episode metrics {name: [A, S, N]}, "frames" [A, S, N, H + 1, *O]
    and "goal_observations" [A, S, N, *O]."""
    count, per_call = int(goals.image.shape[0]), trainer.config.num_eval_envs
    goals = jax.tree.map(np.asarray, goals)
    key = np.asarray(key, np.uint32)
    parts = []
    for first in range(0, count, per_call):
        ids = np.minimum(np.arange(first, first + per_call), count - 1)  # the last call repeats its last goal
        episodes = trainer.evaluate(snapshots, fresh_episodes(trainer.spec, key, first,
                                                              jax.tree.map(lambda leaf, ids=ids: leaf[ids], goals)))
        parts.append(jax.device_get((episodes.metrics, episodes.frames, episodes.goal_observations)))
    metrics, frames, goal_observations = jax.tree.map(lambda *chunks: np.concatenate(chunks, axis=2)[:, :, :count],
                                                      *parts)
    return {**metrics, "frames": frames, "goal_observations": goal_observations}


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


# ----------------------------------------------------------------------------- init


def run_keys(rng) -> dict:
    """The keys a run's state starts from, by part (one run's rng)."""
    env_key, eval_key, model_key, sac_key, run_key = jax.random.split(rng, 5)
    return {"env": env_key, "eval": eval_key, "model": model_key, "sac": sac_key, "run": run_key,
            "baseline": jax.random.fold_in(rng, 5)}


def init_run(spec: LearnerSpec, rng, alpha, env_state, eval_env_state) -> RunState:
    """One run's first state around env states already reset (`init_grid` resets every
    run's envs in one batch)."""
    config, model = spec.config, spec.model
    keys = run_keys(rng)
    model_state = model.init(keys["model"])
    latent_dim = model.latent_dim
    return RunState(
        rng=keys["run"],
        alpha=jnp.asarray(alpha, jnp.float32),
        env_state=env_state,
        eval_env_state=None if config.eval_on_exploration_envs else eval_env_state,
        replay=replay_lib.init_replay_buffer(spec.replay_config),
        skew=SkewCache.empty(config.replay_capacity),
        model=model_state,
        sac=init_sac(keys["sac"], latent_dim, latent_dim, spec.replay_config.action_dim, spec.sac_config),
        baseline=init_method_state(spec, model_state, keys["baseline"]),
    )


def init_method_state(spec: LearnerSpec, model_state, rng) -> dict:
    """A fresh run's `RunState.baseline`: the method's `init_state` ({} without one)."""
    init_state = spec.method.init_state
    return {} if init_state is None else init_state(spec, model_state, rng)


def reset_envs(spec: LearnerSpec, env_keys):
    """Env states [..., n] from keys [..., n, 2]: every env of every run in ONE vmap of the
    env's reset (traced once for all of them and for the evaluation's fresh envs)."""
    flat = env_keys.reshape((-1, env_keys.shape[-1]))
    states = jax.vmap(traced_once(spec.env.reset))(flat)
    return jax.tree.map(lambda leaf: leaf.reshape(env_keys.shape[:-1] + leaf.shape[1:]), states)


def init_grid(spec: LearnerSpec, rng, alphas, num_seeds: int) -> LearnerCarry:
    """The first carry: runs [A, S] (seed s starts from the same key for every alpha, so the
    alphas of a seed share their envs' first states)."""
    config = spec.config
    seed_keys = jax.random.split(rng, num_seeds)
    keys = jax.vmap(run_keys)(seed_keys)  # [S, 2] each
    env_keys = jax.vmap(lambda key: jax.random.split(key, config.num_envs))(keys["env"])  # [S, E, 2]
    eval_keys = jax.vmap(lambda key: jax.random.split(key, config.num_eval_envs))(keys["eval"])  # [S, n, 2]
    count = config.num_envs + (0 if config.eval_on_exploration_envs else config.num_eval_envs)
    states = reset_envs(spec, jnp.concatenate([env_keys, eval_keys], axis=1)[:, :count])  # [S, E (+ n)]
    num_alphas = alphas.shape[0]
    grid = lambda tree: jax.tree.map(lambda leaf: jnp.broadcast_to(leaf, (num_alphas,) + leaf.shape), tree)  # noqa: E731
    inputs = {"rng": grid(seed_keys), "alpha": jnp.broadcast_to(jnp.asarray(alphas, jnp.float32)[:, None],
                                                                (num_alphas, num_seeds)),
              "env_state": grid(jax.tree.map(lambda leaf: leaf[:, :config.num_envs], states)),
              "eval_env_state": grid(jax.tree.map(lambda leaf: leaf[:, config.num_envs:], states))}
    runs = over_runs(lambda run, _: init_run(spec, run["rng"], run["alpha"], run["env_state"],
                                             run["eval_env_state"]))(inputs, None)
    zero = jnp.zeros((), jnp.int32)
    return LearnerCarry(runs=runs, clock=Clock(iteration=zero, env_steps=zero, vae_phases=zero))


def start_grid(spec: LearnerSpec, rng, alphas, num_seeds: int) -> tuple[LearnerCarry, PolicySnapshot, Metrics]:
    """The `init` program: the first carry, and what its (untrained) evaluation reads."""
    carry = init_grid(spec, rng, alphas, num_seeds)
    return (carry, *chunk_end(spec, carry))


def _validate_alphas(alphas) -> np.ndarray:
    values = np.asarray(alphas, np.float32).reshape(-1)
    if values.size < 1:
        raise ValueError("alphas must hold at least one value")
    skew.validate_alpha(values)
    if len(set(values.tolist())) != values.size:
        raise ValueError(f"alphas={values.tolist()} has duplicates")
    return values


class Trainer(NamedTuple):
    """The learner's programs for one static configuration (`make_train`). The jitted ones
    may be replaced by their compiled forms (`learner.compile_chunk_programs`)."""

    spec: LearnerSpec  # the static settings the phases close over (module-level functions take it)
    alphas: tuple[float, ...]
    start: Callable  # (rng, num_seeds) -> (carry, snapshot [A, S], buffer metrics)  (jitted "init"), placed
    place: Callable  # carry -> carry on the trainer's devices (a restored checkpoint)
    train_chunk: Callable  # carry -> (carry, TrainOutputs)      (jitted, donates carry)
    evaluate: Callable  # (snapshots [A, S], EpisodeRequest) -> Episodes [A, S]   (jitted: every episode played)
    sample_goal_observations: Callable  # (carry, rng, n) -> [A, S, n, *O]  (jitted; n static)
    phases: dict  # name -> carry -> (carry, metrics [A, S]); one phase alone (jitted, for profiling)
    snapshot_like: Callable  # num_seeds -> PolicySnapshot of shape structs [A, S] (a restore target)

    @property
    def config(self) -> LearnerConfig:
        return self.spec.config

    @property
    def model(self) -> ObservationModel:
        return self.spec.model

    @property
    def sac_config(self) -> SACConfig:
        return self.spec.sac_config

    @property
    def replay_config(self) -> replay_lib.ReplayConfig:
        return self.spec.replay_config

    def init(self, rng, num_seeds: int) -> LearnerCarry:
        """The first carry of num_seeds seeds per alpha (the `start` program's carry)."""
        return self.start(rng, num_seeds)[0]

    def run_chunk(self, carry: LearnerCarry) -> tuple[LearnerCarry, ChunkOutputs]:
        """A chunk and its evaluation when due (`learner.run_chunk`)."""
        return run_chunk(self, carry)


def compile_chunk_programs(trainer: Trainer, carry: LearnerCarry) -> Trainer:
    """The trainer whose `train_chunk` and `evaluate` are compiled for this carry's shapes and
    layout, both traced and lowered in turn, then compiled side by side in threads (XLA
    releases the GIL while it compiles)."""
    lowered = {"train_chunk": trainer.train_chunk.lower(carry)}
    if run_mesh_of(trainer.spec, carry) is None:  # sharded runs: `evaluate` compiles at its first call, for their layout
        snapshots = jax.eval_shape(lambda c: chunk_end(trainer.spec, c)[0], carry)
        lowered["evaluate"] = trainer.evaluate.lower(snapshots, own_evaluation(trainer.spec, 0))
    with concurrent.futures.ThreadPoolExecutor(max_workers=len(lowered)) as pool:
        futures = {name: pool.submit(program.compile) for name, program in lowered.items()}
        compiled = {name: future.result() for name, future in futures.items()}
    return trainer._replace(**compiled)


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
    if (model.encode_posterior is None) != (model.posterior_log_density is None):
        raise ValueError(f"model {model.name!r}: encode_posterior and posterior_log_density come together (the "
                         f"refresh stores what the density pass reads); got only one of them")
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

    start_jit = jax.jit(named("init", lambda rng, alphas, num_seeds: start_grid(spec, rng, alphas, num_seeds)),
                        static_argnums=2)

    def start(rng, num_seeds: int) -> tuple[LearnerCarry, PolicySnapshot, Metrics]:
        if not isinstance(num_seeds, int) or isinstance(num_seeds, bool) or num_seeds < 1:
            raise ValueError(f"num_seeds={num_seeds!r} must be an int >= 1")
        carry, snapshot, buffer_metrics = start_jit(rng, alpha_values, num_seeds)
        return place(carry), snapshot, buffer_metrics

    def place(carry: LearnerCarry) -> LearnerCarry:
        """The carry on the trainer's devices: committed to one device, as a restored
        checkpoint is (jit's cache keys on committedness, so a fresh and a restored carry
        share one compiled program), or sharded over several."""
        mesh = run_mesh_of(spec, carry)
        return jax.device_put(carry, jax.devices()[0]) if mesh is None else sharding.place_carry(carry, mesh)

    def sample_goal_observations(carry: LearnerCarry, rng, n: int):
        return over_runs(lambda run, _: model.sample_goal_observations(run.model, rng, n))(carry.runs, carry.clock)

    def snapshot_like(num_seeds: int) -> PolicySnapshot:
        return jax.eval_shape(lambda rng: start_grid(spec, rng, alpha_values, num_seeds)[1], jax.random.PRNGKey(0))

    return Trainer(
        spec=spec, alphas=tuple(float(a) for a in alpha_values), start=start, place=place,
        train_chunk=jax.jit(keeping_layout(spec, lambda carry: train_chunk(spec, carry), "train_chunk"),
                            donate_argnums=0),
        evaluate=jax.jit(named("evaluate", lambda snapshots, request: evaluate_snapshots(spec, snapshots, request))),
        sample_goal_observations=jax.jit(sample_goal_observations, static_argnums=2),
        phases={name: phase_alone(spec, name) for name in PHASES},
        snapshot_like=snapshot_like,
    )


def phase_alone(spec: LearnerSpec, name: str):
    """One phase of an iteration for every run, outside the schedule, for profiling
    (`experiments.diagnostics.bench_learner --phases`): "rollout" (E envs × episodes × H steps and
    the replay writes), "sac" (`sac_updates_per_iteration` updates), "vae" (`skew_batches`
    VAE batches and the latent refresh of every run, then the density pass and weights of
    the alpha != 0 runs), "refresh" (its last part: latent refresh, density pass and
    weights), "density" (the density pass and weights alone), "evaluate" (evaluation number
    0 of the runs' policies, the envs left as they were). The clock is not
    advanced and the runs' rng keys are not split, so repeated calls repeat the same work
    (timing only, not training)."""
    skew_batches = jnp.asarray(spec.config.vae_schedule.skew_batches, jnp.int32)
    per_run = {
        "rollout": lambda run, clock, key: rollout(spec, run, clock, key)[:2],
        "sac": lambda run, clock, key: sac_phase(spec, run, clock, key),
        "vae": lambda run, clock, key: train_vae(spec, run, clock, key, skew_batches),
        "refresh": lambda run, clock, key: (refresh_run_latents(spec, run), {}),
        "density": None,
        "evaluate": None,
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
        if name == "evaluate":
            metrics = evaluate_snapshots(spec, chunk_end(spec, carry)[0], own_evaluation(spec, 0)).means
        return carry.replace(runs=runs), metrics

    return jax.jit(named(f"phase_{name}", apply), donate_argnums=0)


