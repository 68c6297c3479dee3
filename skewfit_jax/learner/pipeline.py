"""From the phases to the trainer's programs, and how the host runs them chunk by chunk.

A chunk (`train_chunk`: `iterations_per_evaluation` iterations of every run in one
`lax.scan`), the chunk and its evaluation as the host runs them (`chunk_runner`,
`ChunkPipeline`), the first carry (`init_run`, `init_grid`), `make_train` (the `Trainer` of
jitted programs), one phase alone for profiling (`phase_alone`) and the host-side summary of
a finished chunk (`summarise_chunk`).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.base import Goal
from skewfit_jax import replay as replay_lib
from skewfit_jax import sharding, skew
from skewfit_jax.goal_distribution import SkewCache, skew_refresh
from skewfit_jax.learner import baselines
from skewfit_jax.learner.carry import (
    PHASES,
    ChunkOutputs,
    Clock,
    LearnerCarry,
    LearnerSpec,
    Metrics,
    RunState,
    Trainer,
    TrainOutputs,
    keeping_layout,
    named,
    over_runs,
    run_mesh_of,
)
from skewfit_jax.learner.evaluation import evaluate_all, evaluate_run, evaluate_snapshots, policy_snapshot, run_policy
from skewfit_jax.learner.iteration import iterate_all, refresh_run_latents, rollout, sac_phase, train_vae
from skewfit_jax.learner.schedule import evaluation_due
from skewfit_jax.learner_config import LearnerConfig
from skewfit_jax.observation_models import ObservationModel
from skewfit_jax.sac import SACConfig, init_sac

# ----------------------------------------------------------------------------- a chunk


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


def chunk_programs(trainer: Trainer) -> dict[str, Callable]:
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
    baseline_key = jax.random.fold_in(rng, 5)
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
        baseline=baselines.init_baseline_state(spec, model_state, baseline_key),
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
    (`experiments.diagnostics.bench_learner --phases`): "rollout" (E envs × episodes × H steps and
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
