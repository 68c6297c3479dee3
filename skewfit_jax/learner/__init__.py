"""The fused Skew-Fit learner: rollout → render → encode → replay → SAC → VAE → skew, in one jit.

`make_train(config, env, model, sac_config, eval_goals, alphas)` closes over static settings
and returns a `Trainer` of programs over ONE carry pytree (`LearnerCarry`):

    carry, snapshot, buffer = trainer.start(rng, num_seeds)   the `init` program: leaves [A, S, ...]
                                                              + a shared Clock, the untrained snapshot
    carry, out = trainer.train_chunk(carry)                   (jitted, carry donated) a `lax.scan`
                                                              over `iterations_per_evaluation` iterations
    episodes = trainer.evaluate(snapshots, request)           (jitted) every episode a policy plays
    carry, outputs = learner.run_chunk(trainer, carry)        the two: the one way to run a chunk
    trainer = learner.compile_chunk_programs(trainer, carry)  both compiled side by side

The parts, in the order of one iteration. The phases are module-level pure functions of a
`LearnerSpec` (the static settings) and one run's state; where goals come from and the skew
weights live in `skewfit_jax.goal_distribution`.

    carry.py       what a run's state is: RunState, the shared Clock, LearnerCarry (the
                   carry), LearnerSpec, TrainOutputs / ChunkOutputs; over_runs (the [A, S]
                   vmap), the device layout (run_mesh_of, keeping_layout); the shapes
    schedule.py    which phases the iteration at a clock runs (phase_flags, batches_due,
                   vae_batches_due), evaluation_due / evaluation_index, advance_clock; a
                   skippable phase (phase_if) and one trace of the env's step (traced_once)
    iteration.py   one iteration: 1. rollout (run_episode), 2. SAC (sac_phase), 3. VAE and
                   latent refresh (train_vae), 4. the skew refresh of the grid; iterate_run
                   (one run), iterate_all (every run); the method's own steps in them
                   (after_rollout, reward_function, refresh_method_latents) call the
                   functions of `LearnerSpec.method`, a `skewfit_jax.method.Method` that
                   `skewfit_jax.baselines.registry` builds from the config
    evaluation.py  the deterministic policy's episodes: PolicySnapshot, EpisodeRequest (a
                   run's own evaluation, or fresh envs towards given goals), Episodes,
                   evaluation_goals, evaluate_snapshots (the `evaluate` program)
    pipeline.py    a chunk (train_chunk), run_chunk, play_fresh_episodes, start_grid,
                   make_train and the Trainer, compile_chunk_programs, phase_alone,
                   summarise_chunk

Every name below is importable as `skewfit_jax.learner.<name>`.
"""

from skewfit_jax.learner.carry import (
    PHASES,
    ChunkOutputs,
    Clock,
    LearnerCarry,
    LearnerSpec,
    Metrics,
    RunState,
    TrainOutputs,
    over_runs,
)
from skewfit_jax.learner.evaluation import (
    EpisodeRequest,
    Episodes,
    PolicySnapshot,
    evaluation_goals,
    fresh_episodes,
    own_evaluation,
    policy_snapshot,
)
from skewfit_jax.learner.iteration import iterate_all, iterate_run, rollout, sac_phase, train_vae
from skewfit_jax.learner.pipeline import (
    Trainer,
    chunk_end,
    compile_chunk_programs,
    evaluate_carry,
    init_grid,
    make_train,
    play_fresh_episodes,
    run_chunk,
    summarise_chunk,
    train_chunk,
)
from skewfit_jax.learner.schedule import evaluation_due, evaluation_index, phase_flags, vae_batches_due

__all__ = [
    # carry.py
    "Metrics", "Clock", "RunState", "LearnerCarry", "TrainOutputs", "ChunkOutputs", "PHASES", "LearnerSpec",
    "over_runs",
    # schedule.py
    "vae_batches_due", "phase_flags", "evaluation_due", "evaluation_index",
    # iteration.py
    "rollout", "sac_phase", "train_vae", "iterate_run", "iterate_all",
    # evaluation.py
    "PolicySnapshot", "EpisodeRequest", "Episodes", "policy_snapshot", "evaluation_goals",
    "own_evaluation", "fresh_episodes",
    # pipeline.py
    "Trainer", "make_train", "train_chunk", "chunk_end", "run_chunk", "compile_chunk_programs", "play_fresh_episodes",
    "evaluate_carry", "init_grid", "summarise_chunk",
]
