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
chunk (`experiments.diagnostics.program_census` counts both). With `overlap_evaluation` the chunk's
rollout also runs the evaluation the previous chunk owes (the policy it evaluates is the one
the rollout acts with), batched with the exploration's env steps: an evaluation is 100
sequential env steps of a few envs, latency on a GPU, and beside the rollout it costs no
sequential steps of its own. `ChunkPipeline` hands each chunk over once its evaluation is
done; `Trainer.evaluate` still runs the untrained policy's evaluation, the last one and any
that a checkpoint cannot wait for.

The parts, in the order of one iteration. The phases are module-level pure functions of a
`LearnerSpec` (the static settings) and one run's state; where goals come from and the skew
weights live in `skewfit_jax.goal_distribution`.

    carry.py       what a run's state is: RunState, the shared Clock, LearnerCarry (the
                   carry), LearnerSpec, TrainOutputs / ChunkOutputs, Trainer; over_runs (the
                   [A, S] vmap), the device layout (run_mesh_of, keeping_layout); the shapes
    schedule.py    which phases the iteration at a clock runs (phase_flags, batches_due,
                   vae_batches_due), evaluation_due, advance_clock; a skippable phase
                   (_phase_if) and one trace of the env's step (traced_once)
    iteration.py   one iteration: 1. rollout (run_episode, with the owed evaluation's lanes
                   beside it), 2. SAC (sac_phase), 3. VAE and latent refresh (train_vae),
                   4. the skew refresh of the grid; iterate_run (one run), iterate_all (every run)
    baselines.py   the comparison methods' state (RunState.baseline) and their steps in an
                   iteration: goal buffer and GAN rounds after the rollout, rewards and the
                   ICM / DISCERN steps in SAC, their latents at a refresh
    evaluation.py  the deterministic policy on the evaluation goals at the end of a chunk:
                   PolicySnapshot, evaluation_goals, evaluate_policy, evaluate_all (the
                   `evaluate` program), evaluate_snapshots / run_policy (saved snapshots)
    pipeline.py    a chunk (train_chunk), the host's view of chunks and their evaluations
                   (chunk_runner, ChunkPipeline), init_grid, make_train, phase_alone,
                   summarise_chunk

Every name below is importable as `skewfit_jax.learner.<name>`.
"""

from skewfit_jax.goal_distribution import goal_sampling_cdf, relabel_goal_sampler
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
from skewfit_jax.learner.evaluation import (
                                       PolicySnapshot,
                                       evaluate_all,
                                       evaluate_policy,
                                       evaluate_run,
                                       evaluate_snapshots,
                                       evaluation_episode,
                                       evaluation_goals,
                                       inference_model_state,
                                       policy_snapshot,
                                       run_policy,
)
from skewfit_jax.learner.iteration import (
                                       EvaluationLanes,
                                       incoming_evaluation_lanes,
                                       iterate_all,
                                       iterate_run,
                                       refresh_run_latents,
                                       rollout,
                                       run_episode,
                                       sac_phase,
                                       train_vae,
)
from skewfit_jax.learner.pipeline import (
                                       ChunkPipeline,
                                       chunk_programs,
                                       chunk_runner,
                                       init_grid,
                                       init_run,
                                       make_train,
                                       phase_alone,
                                       summarise_chunk,
                                       train_chunk,
)
from skewfit_jax.learner.schedule import (
                                       advance_clock,
                                       batches_due,
                                       evaluation_due,
                                       phase_flags,
                                       traced_once,
                                       vae_batches_due,
)

__all__ = [
    # carry.py
    "Metrics", "Clock", "RunState", "LearnerCarry", "TrainOutputs", "ChunkOutputs", "PHASES", "LearnerSpec",
    "Trainer", "run_mesh_of", "over_runs", "named", "keeping_layout",
    # schedule.py
    "vae_batches_due", "batches_due", "phase_flags", "advance_clock", "evaluation_due", "traced_once",
    # iteration.py
    "EvaluationLanes", "run_episode", "rollout", "sac_phase", "train_vae", "refresh_run_latents",
    "incoming_evaluation_lanes", "iterate_run", "iterate_all",
    # evaluation.py
    "PolicySnapshot", "inference_model_state", "policy_snapshot", "evaluation_goals", "evaluation_episode",
    "evaluate_policy", "evaluate_run", "evaluate_snapshots", "run_policy", "evaluate_all",
    # pipeline.py
    "train_chunk", "chunk_programs", "chunk_runner", "ChunkPipeline", "init_run", "init_grid", "make_train",
    "phase_alone", "summarise_chunk",
    # skewfit_jax.goal_distribution, as the learner uses them
    "goal_sampling_cdf", "relabel_goal_sampler",
]
