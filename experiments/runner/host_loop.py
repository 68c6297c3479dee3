"""The host loop every RL experiment shares: init or resume, compile, chunks, progress,
checkpoints and the run folder (`experiments/README` of the outputs: module docstring).

A task (`experiments.runner.presets` for the image tasks, `experiments.pointmass`) builds a `Task`
(env, observation model, learner / SAC configs, evaluation goals, plots) from the parsed
arguments, and `run(task, args, settings)` trains every (alpha, seed) run in ONE jitted
program (`skewfit_jax.learner`), calling it once per evaluation period ("chunk"); between
chunks the host only logs, plots and checkpoints. Writes to --out DIR:

    args.json          the arguments (what --resume re-reads)
    metrics.jsonl      one line per chunk and run: chunk, env_steps, seed, alpha, evaluated,
                       every evaluation metric (chunks after the pre-collection) and the
                       chunk's mean training and exploration metrics (train/...)
    summary.json       final metrics per alpha and seed, wall and compile time (compilations:
                       every program this process traced, lowered and compiled), configs,
                       the protocol's settings, the runtime (precision, devices, versions)
    learning_curve.png, eval_metrics.png, goal_samples.png (+ .npy), exploration_pickups.png,
                       reached_goals.png (+ .npz: image tasks, the final evaluation's goals and
                       the frames its episodes ended in) (`experiments.runner.plots`)
    videos/            image tasks: `<chunk>/alpha=<a>_seed=<s>.mp4`, the first --video-episodes
                       episodes of that evaluation (goal | observation), every --video-every
                       evaluations, and `final/` (`experiments.runner.videos`)
    tensorboard/       every metrics row as scalars, one subfolder per run, plus images of the
                       videos' episodes and the goal samples (`experiments.runner.tensorboard_log`;
                       a resumed run rewrites the scalars from metrics.jsonl, not the images)
    exports/           policy + VAE of every run before each evaluation, the newest
                       --keep-exports (`experiments.runner.policy_export`, `experiments.evaluate`)
    checkpoints/       the whole carry (orbax), every --checkpoint-every chunks, at the
                       end and on SIGINT / SIGTERM (after the chunk in flight, `run`);
                       `--resume DIR` continues bit-identically
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable

import jax
import numpy as np

from experiments.runner import final_outputs, plots, policy_export, videos
from experiments.runner.records import check_finite, chunk_rows, format_evaluation, make_summary
from experiments.runner.run_folder import (
    RunLock,
    Stopped,
    StopSignals,
    append_rows,
    read_rows,
    signal_name,
    write_json,
    write_rows,
)
from experiments.runner.task import Task, checkpoint_every_of
from skewfit_jax import checkpoint, learner, replay, runtime
from skewfit_jax.observation_models import ObservationModel

DEFAULT_CHECKPOINT_MINUTES = 10.0  # paper presets: a checkpoint every 10 minutes of training
DEFAULT_VIDEO_EVERY = {"quick": 1, "paper": 10}  # evaluations between videos


def observations_are_images(model: ObservationModel) -> bool:
    return len(model.observation_shape) == 3 and model.observation_shape[-1] == 3


def goal_grid(samples: np.ndarray, columns: int = 4) -> np.ndarray:
    """[n, H, W, 3] images -> one [rows * H, columns * W, 3] uint8 grid (blank cells white)."""
    samples = np.asarray(samples)
    if samples.dtype != np.uint8:
        samples = (np.clip(samples, 0.0, 1.0) * 255).round().astype(np.uint8)
    n, h, w, c = samples.shape
    rows = -(-n // columns)
    grid = np.full((rows * h, columns * w, c), 255, np.uint8)
    for i in range(n):
        grid[(i // columns) * h:(i // columns + 1) * h, (i % columns) * w:(i % columns + 1) * w] = samples[i]
    return grid


def write_evaluation_videos(episodes, folder: str, count: int, metric: str, writers, env_steps: int,
                            alphas) -> tuple[list[str], dict]:
    """One video per run of the first `count` episodes of an evaluation (`learner.Episodes`,
    whose frames every evaluation keeps), and an image of each run's first episode to
    TensorBoard. Returns the video paths and, for every episode of the evaluation, {"goals",
    "final_frames": [A, S, n, *O] uint8, "final_metric": [A, S, n]}."""
    all_frames, all_goals, all_final = (np.asarray(x) for x in jax.device_get(
        (episodes.frames, episodes.goal_observations, episodes.metrics[metric])))
    frames, goals, final = all_frames[:, :, :count], all_goals[:, :, :count], all_final[:, :, :count]
    paths = videos.write_run_videos(folder, frames, goals, final, metric, alphas)
    for a in range(frames.shape[0]):
        for s in range(frames.shape[1]):
            writers.image(a, s, "evaluation_episode", videos.frame_strip(frames[a, s, 0], goals[a, s, 0]), env_steps)
    return paths, {"goals": all_goals, "final_frames": all_frames[:, :, :, -1], "final_metric": all_final}


def make_trainer(task: Task, alphas, devices=None) -> learner.Trainer:
    """The learner of a task (training, `experiments.evaluate`), on `devices` (default one)."""
    return learner.make_train(task.learner_config, task.env, task.model, task.sac_config, task.eval_goals, alphas,
                              buffer_metrics=task.buffer_metrics, eval_goal_sampler=task.eval_goal_sampler,
                              devices=devices)


def select_devices(requested: int | None, num_alphas: int, num_seeds: int) -> list:
    """The first `requested` devices (default: all visible), checked against the run grid."""
    from skewfit_jax import sharding

    visible = jax.devices()
    count = len(visible) if requested is None else requested
    if count > len(visible):
        raise SystemExit(f"--devices {count}: only {len(visible)} {visible[0].platform} device(s) visible")
    try:
        sharding.grid_shape(num_alphas, num_seeds, count)
    except ValueError as error:
        hint = "" if requested is not None else " (--devices defaults to every visible device; pass --devices)"
        raise SystemExit(f"--{error}{hint}") from None
    return visible[:count]


def refuse_pre_collection_misfit(pre_collection_env_steps: int, total_env_steps: int, steps_per_chunk: int) -> None:
    """A pre-collection must end on a chunk boundary (else the first evaluated chunk mixes
    collected and trained iterations, and no untrained evaluation exists) and before the
    run's end (else no chunk is evaluated and the run has no result)."""
    if pre_collection_env_steps % steps_per_chunk:
        raise SystemExit(f"--pre-collection-steps={pre_collection_env_steps} must be a multiple of the env steps per "
                         f"evaluation chunk ({steps_per_chunk}): the first evaluation would otherwise follow trained "
                         "iterations and none would score the untrained policy")
    if pre_collection_env_steps >= total_env_steps:
        raise SystemExit(f"--pre-collection-steps={pre_collection_env_steps} leaves no evaluated chunk in a run of "
                         f"{total_env_steps} env steps: pass --env-steps above it")


def refuse_to_overwrite_a_run(out: str) -> None:
    """A fresh run into a DIR that already holds a run's checkpoints stops at once (not at
    its first save, minutes later) and says how to continue or where to go instead."""
    step = checkpoint.latest_step(os.path.join(out, "checkpoints"))
    if step is not None:
        raise SystemExit(f"--out {out} already holds a run (checkpoint after {step} chunks in "
                         f"{os.path.join(out, 'checkpoints')}): continue it with --resume {out}, or pass "
                         f"another --out, or delete that directory first")


def run(task: Task, args, settings: dict, stop: StopSignals | None = None) -> dict:
    """The host loop; returns the summary dict (also written to summary.json).
    `settings`: what `runtime.configure_jax` returned (call it before building the task).
    `stop`: the signals' handler `main` opened before the task was built (None: one of its own).

    The run folder has one writer at a time (`run_folder.RunLock`). SIGINT and SIGTERM
    (`run_folder.StopSignals`): until the first chunk starts (building, compiling, the
    untrained evaluation) and while the final outputs are written, the process ends at once
    with one line saying what is on disk; while training, the chunk in flight finishes, its
    rows, export and a checkpoint are written, and the run exits with 128 + the signal's
    number. A second signal waits for that save; a third ends the process at once (the newest
    complete checkpoint stays resumable)."""
    if stop is None:
        with StopSignals(report=lambda line: print(f"[{task.name}] {line}", flush=True)) as own:
            return run(task, args, settings, own)
    out = args.out
    if not args.resume:
        refuse_to_overwrite_a_run(out)
    created = not os.path.exists(out)
    lock = RunLock.acquire(out, report=lambda message: print(f"[{task.name}] {message}", flush=True))

    def leave_the_folder() -> None:
        lock.release()
        if created and os.path.isdir(out) and not os.listdir(out):
            os.rmdir(out)  # a run refused before it wrote anything leaves nothing behind

    stop.before_exit = leave_the_folder
    try:
        with runtime.CompileLog() as compile_log:
            try:
                return _run(task, args, settings, stop, compile_log)
            except Stopped as stopped:
                raise SystemExit(stopped.exit_status) from None
            except Exception as error:
                env_failure(task, out, error)
                raise
    finally:
        stop.at_once(lambda name: f"stopped by {name}")
        leave_the_folder()
        close_env(task)


def close_env(task: Task) -> None:
    """Release what an env outside JAX holds (its drivers, renderers); MJX envs hold nothing."""
    close = getattr(task.env, "close", None)
    if callable(close):
        close()


def env_failure(task: Task, out: str, error: Exception) -> None:
    """SystemExit saying what an env outside JAX raised (`envs_mjx.host.bridge.HostGoalEnv.failure`)
    and what is on disk, when `error` came from it; else nothing (the caller raises `error`)."""
    failure = getattr(task.env, "failure", None)
    if failure is None:
        return
    checkpoint_dir = os.path.join(out, "checkpoints")
    step = checkpoint.latest_step(checkpoint_dir)
    kept = ("no checkpoint was written yet: start the run again" if step is None else
            f"the newest checkpoint (after {step} chunks, {checkpoint_dir}) is intact: continue with --resume {out}")
    raise SystemExit(f"[{task.name}] the env stopped the run: {failure}; {kept}") from error


def _run(task: Task, args, settings: dict, stop: StopSignals, compile_log: runtime.CompileLog) -> dict:
    out = args.out
    resuming = bool(args.resume)
    config = task.learner_config
    alphas = [float(a) for a in args.alpha]
    num_seeds = args.seeds
    num_runs = len(alphas) * num_seeds
    steps_per_chunk = config.env_steps_per_iteration * config.iterations_per_evaluation
    if task.total_env_steps % steps_per_chunk:
        raise SystemExit(f"env steps per run ({task.total_env_steps}) must be a multiple of the env steps per "
                         f"evaluation chunk ({steps_per_chunk} = {config.env_steps_per_iteration} per iteration × "
                         f"{config.iterations_per_evaluation} iterations)")
    num_chunks = task.total_env_steps // steps_per_chunk
    refuse_pre_collection_misfit(config.pre_collection_env_steps, task.total_env_steps, steps_per_chunk)
    if not resuming:
        with open(os.path.join(out, "args.json"), "w") as f:
            json.dump(vars(args), f, indent=2)
    checkpoint_every = checkpoint_every_of(args)
    checkpoint_minutes = getattr(args, "checkpoint_minutes", None)
    if checkpoint_minutes is None and checkpoint_every is None:
        checkpoint_minutes = DEFAULT_CHECKPOINT_MINUTES
    checkpoint_dir = os.path.join(out, "checkpoints")
    metrics_path = os.path.join(out, "metrics.jsonl")
    tag = f"[{task.name}]"

    def start_up(stage: str) -> None:
        """Until training starts a signal ends the process at once, saying what is on disk."""
        def why(name: str) -> str:
            step = checkpoint.latest_step(checkpoint_dir)
            kept = ("nothing was trained and no checkpoint written: start the run again" if step is None else
                    f"the newest checkpoint (after {step} chunks, {checkpoint_dir}) is unchanged: continue with "
                    f"--resume {out}")
            return f"stopped by {name} while {stage}; {kept}"
        stop.at_once(why)

    start_up("building the learner")
    devices = select_devices(getattr(args, "devices", None), len(alphas), num_seeds)
    trainer = make_trainer(task, alphas, devices)
    buffer_bytes = replay.replay_memory_bytes(trainer.replay_config)
    print(f"{tag} preset={args.preset} alphas={alphas} seeds={num_seeds} env_steps/run={task.total_env_steps} "
          f"({num_chunks} chunks of {steps_per_chunk}) E={config.num_envs} backend={settings['backend']} "
          f"devices={len(devices)}", flush=True)
    print(f"{tag} replay buffer: {buffer_bytes / 2**20:.1f} MiB per run × {num_runs} runs = "
          f"{buffer_bytes * num_runs / 2**30:.3f} GiB ({config.replay_capacity} slots of "
          f"{trainer.replay_config.image_shape} {trainer.replay_config.observation_dtype})", flush=True)

    init_key = runtime.raw_key(args.seed)
    start_chunk, wall_before, protected_step = 0, 0.0, None
    say = lambda message: print(f"{tag} {message}", flush=True)  # noqa: E731
    if resuming:
        start_up("restoring the checkpoint")
        if checkpoint.latest_step(checkpoint_dir) is None:
            raise SystemExit(f"--resume {out}: no checkpoint in {checkpoint_dir}")
        target = jax.eval_shape(lambda key: trainer.init(key, num_seeds), init_key)
        try:
            carry, metadata, step = checkpoint.restore_newest_valid(checkpoint_dir, target, report=say)
        except checkpoint.CorruptCheckpoint as error:
            raise SystemExit(f"--resume {out}: {error}") from None
        except ValueError as error:
            raise SystemExit(f"--resume {out}: the checkpoint does not fit this configuration: {error}") from None
        carry = trainer.place(carry)  # on this run's devices (any count: the checkpoint is not sharded on disk)
        start_chunk, wall_before = int(metadata["completed_chunks"]), float(metadata["wall_seconds"])
        protected_step = step  # verified just now: the retention keeps it until newer ones exist
        kept = [row for row in read_rows(metrics_path, report=say) if row["chunk"] <= start_chunk]
        write_rows(metrics_path, kept)
        policy_export.drop_exports_after(out, start_chunk)
        say(f"resumed from {checkpoint_dir}/{step}: {start_chunk}/{num_chunks} chunks done")
    else:
        start_up("initialising the runs")
        carry, start_snapshot, start_buffer_metrics = trainer.start(init_key, num_seeds)
        if os.path.exists(metrics_path):
            os.remove(metrics_path)

    start_up("compiling")
    t_compile = time.perf_counter()
    if start_chunk < num_chunks:
        trainer = learner.compile_chunk_programs(trainer, carry)
    else:  # --resume of a finished run: nothing to train, only the final outputs to write
        say(f"all {num_chunks} chunks are done: writing the final outputs again")
    # The untrained policy is evaluated at env step 0 (chunk 0), unless a pre-collection comes
    # first: its last chunk's evaluation (nothing trained yet) is the untrained one then.
    evaluate_untrained = not resuming and config.pre_collection_env_steps == 0
    compile_seconds = time.perf_counter() - t_compile
    print(f"{tag} compiled in {compile_seconds:.1f}s", flush=True)

    from experiments.runner.tensorboard_log import RunWriters

    writers = RunWriters(os.path.join(out, "tensorboard"), alphas, num_seeds)
    if resuming:
        writers.scalars(read_rows(metrics_path, report=say))
    video_every = getattr(args, "video_every", None)
    video_every = DEFAULT_VIDEO_EVERY[args.preset] if video_every is None else video_every
    video_episodes = min(getattr(args, "video_episodes", 2), config.num_eval_envs)
    keep_exports = getattr(args, "keep_exports", 3)
    make_videos = observations_are_images(task.model)
    say(f"evaluations: {config.num_eval_envs} episodes per run after each chunk"
        + (" on the exploration envs" if config.eval_on_exploration_envs else ""))
    if make_videos:
        when = f"every {video_every} evaluations and at the end" if video_every else "of the final evaluation only"
        say(f"videos: {video_episodes} evaluation episodes per run {when} "
            f"({'MP4' if videos.mp4_available() else 'GIF: imageio-ffmpeg is not installed'}) in {out}/videos")
    else:
        say(f"videos: none (the observations are {task.model.observation_shape} states, not images)")
    last_evaluation = None  # the newest evaluation: (snapshots, its number, env steps, its Episodes)
    seconds = {"training": 0.0, "evaluation": 0.0}  # summary.json "seconds", this process's

    t_start = time.perf_counter()
    if evaluate_untrained:
        start_up("evaluating the untrained policy")
        t_evaluation = time.perf_counter()
        carry, episodes, evaluation = learner.evaluate_carry(trainer, carry, start_snapshot, start_buffer_metrics, 0)
        evaluation = {k: np.asarray(v) for k, v in jax.device_get(evaluation).items()}
        seconds["evaluation"] += time.perf_counter() - t_evaluation
        untrained_rows = chunk_rows(0, 0, alphas, num_seeds, evaluation, {})
        append_rows(metrics_path, untrained_rows)
        writers.scalars(untrained_rows)
        print(f"{tag} untrained policy: {task.headline_metric} {format_evaluation(evaluation, task.headline_metric, alphas)}",
              flush=True)

    checkpoint_bytes = sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves(carry)
                           if hasattr(leaf, "dtype") and not jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key))
    cadence = " and ".join(part for part in (f"every {checkpoint_every} chunks" if checkpoint_every else "",
                                             f"every {checkpoint_minutes:g} minutes" if checkpoint_minutes else "")
                           if part)
    say(f"checkpoints: {checkpoint_bytes / 2**30:.2f} GiB each, {cadence}, at the end and on SIGINT / SIGTERM "
        f"(after the chunk in flight; in {checkpoint_dir})")
    last_save_time = time.perf_counter()
    last_saved = start_chunk if resuming else None

    def save(completed_chunks: int) -> None:
        """Write a checkpoint (a stop signal meanwhile waits for it: `StopSignals.deferred`)."""
        nonlocal last_save_time, last_saved, in_flight
        in_flight = f"the checkpoint after chunk {completed_chunks} is being written"
        wall = wall_before + time.perf_counter() - t_start
        checkpoint.save_checkpoint(checkpoint_dir, completed_chunks, carry,
                                   {"completed_chunks": completed_chunks, "wall_seconds": wall,
                                    "env_steps": completed_chunks * steps_per_chunk}, keep=2,
                                   protect=protected_step)
        last_saved, last_save_time = completed_chunks, time.perf_counter()

    def save_due(completed_chunks: int) -> bool:
        if completed_chunks == num_chunks:
            return True
        if checkpoint_every and completed_chunks % checkpoint_every == 0:
            return True
        return bool(checkpoint_minutes) and time.perf_counter() - last_save_time >= 60 * checkpoint_minutes

    def report(chunk: int, outputs, chunk_seconds: float) -> None:
        """Rows, export, videos and progress line of a finished chunk."""
        nonlocal last_evaluation
        train, evaluation = learner.summarise_chunk(outputs)
        valid_slots = np.asarray(jax.device_get(outputs.iteration_metrics["skew_valid_slots"]))
        skewed = np.asarray(jax.device_get(outputs.phase_flags["skew"]), bool)
        measured = valid_slots[skewed][np.isfinite(valid_slots[skewed])]
        check_finite(train, chunk, float(measured.min()) if measured.size else None)
        env_steps = int(outputs.clock.env_steps)
        rows = chunk_rows(chunk, env_steps, alphas, num_seeds, evaluation, train)
        append_rows(metrics_path, rows)
        writers.scalars(rows)
        sac_updates = int(np.sum(jax.device_get(outputs.phase_flags["sac"]))) * config.sac_updates_per_iteration
        if evaluation is not None:
            index = outputs.evaluation_index
            last_evaluation = (outputs.snapshot, index, env_steps, outputs.episodes)
            policy_export.save_export(out, chunk, outputs.snapshot,
                                      {"env_steps": env_steps, "evaluation_index": index,
                                       "alphas": alphas, "seeds": num_seeds}, keep=keep_exports)
            if make_videos and video_every and index % video_every == 0:
                write_evaluation_videos(outputs.episodes, os.path.join(out, "videos", f"{chunk:06d}"),
                                        video_episodes, task.headline_metric, writers, env_steps, alphas)
        elapsed = time.perf_counter() - t_start
        eta = elapsed / (chunk - start_chunk) * (num_chunks - chunk)
        throughput = steps_per_chunk * num_runs / chunk_seconds
        headline = ("pre-collection (no training, no evaluation)" if evaluation is None else
                    f"{task.headline_metric}: {format_evaluation(evaluation, task.headline_metric, alphas)}")
        print(f"{tag} chunk {chunk}/{num_chunks} env steps {chunk * steps_per_chunk}/{task.total_env_steps}"
              f" | {headline}"
              f" | {throughput:,.0f} env steps/s ({num_runs} runs), "
              f"{sac_updates * num_runs / chunk_seconds:,.0f} SAC updates/s"
              f" | elapsed {elapsed:.0f}s eta {eta:.0f}s", flush=True)

    def kept() -> str:
        """What is on disk, said when a third signal ends the process at once."""
        if last_saved is None:
            return "no checkpoint was written yet: nothing to resume"
        return f"the newest complete checkpoint (after {last_saved} chunks) is in {checkpoint_dir}: continue with " \
               f"--resume {out}"

    in_flight = f"chunk {start_chunk + 1}/{num_chunks} is running"  # what a stop signal waits for (said)
    stop.deferred(lambda: in_flight, kept)
    for chunk in range(start_chunk + 1, num_chunks + 1):
        in_flight = f"chunk {chunk}/{num_chunks} is running"
        t_chunk = time.perf_counter()
        carry, outputs = learner.run_chunk(trainer, carry)
        chunk_seconds = time.perf_counter() - t_chunk
        seconds["training"] += outputs.seconds["training"]
        seconds["evaluation"] += outputs.seconds["evaluation"]
        in_flight = f"chunk {chunk}/{num_chunks} has ended and its results are being written"
        report(chunk, outputs, chunk_seconds)
        if save_due(chunk) or stop.requested is not None:
            save(chunk)
        if stop.requested is not None:  # also a signal that came in while the chunk's results were written
            writers.close()
            say(f"stopped by {signal_name(stop.requested)}: saved the carry after {chunk} chunks to "
                f"{checkpoint_dir}; continue with --resume {out}")
            raise Stopped(stop.requested)
    stop.at_once(lambda name: f"stopped by {name} while writing the final outputs; the final checkpoint (after "
                              f"{num_chunks} chunks, {checkpoint_dir}) and metrics.jsonl are complete: --resume {out} "
                              "writes summary.json and the plots again")
    wall_seconds = wall_before + time.perf_counter() - t_start

    rows = read_rows(metrics_path, report=say)
    summary = make_summary(task, args, rows, alphas, num_seeds, wall_seconds, compile_seconds, settings,
                           buffer_bytes, trainer)
    summary_path = os.path.join(out, "summary.json")
    summary["compilations"] = compile_log.summary()
    summary["seconds"] = {**seconds, "note": "this process's training (chunks) and evaluations, wall clock"}
    write_json(summary_path, summary)  # the results first: every derived output below is written on its own
    if last_evaluation is None and policy_export.has_exports(out):  # --resume of a finished run
        snapshots, metadata, _ = policy_export.load_export(out, trainer, num_seeds)
        last_evaluation = (snapshots, int(metadata["evaluation_index"]), int(metadata["env_steps"]), None)
    failures = final_outputs.write_each(
        _trainer_outputs(task, args, out, trainer, carry, alphas, num_seeds, last_evaluation, writers, summary,
                         video_episodes, make_videos, rows), say)
    failures += final_outputs.write_each(  # the figures of the files written just now
        final_outputs.figure_outputs(out, task.name, task.headline_metric, rows, alphas,
                                     getattr(args, "method", "skewfit") or "skewfit",
                                     config.iterations_per_evaluation, task.plot_goal_samples), say)
    writers.close()
    summary["compilations"] = compilations = compile_log.summary()  # the final videos' programs too
    write_json(summary_path, summary)
    print(f"{tag} compiled {compilations['programs']} programs in this process: tracing "
          f"{compilations['trace_s']:.1f}s, lowering {compilations['lower_s']:.1f}s, compiling "
          f"{compilations['compile_s']:.1f}s (summary.json: compilations)", flush=True)
    whole_set = summary.get("final_goal_set")
    print(f"{tag} done: {task.headline_metric} at the last evaluation "
          + final_outputs.format_headline(summary["final_headline"])
          + (f" | over the final goal set ({whole_set['episodes_per_run']} goals per run) "
             + final_outputs.format_headline(whole_set["headline"]) if whole_set else "")
          + f" | wall {wall_seconds:.1f}s + compile {compile_seconds:.1f}s | wrote {out}", flush=True)
    if failures:
        print(f"{tag} {len(failures)} output(s) not written: " + "; ".join(failures)
              + f" (metrics.jsonl, summary.json and the final checkpoint are complete; `python -m "
              f"experiments.plot_results {out}` redraws the figures)", flush=True)
        raise SystemExit(final_outputs.EXIT_OUTPUTS_MISSING)
    return summary


def _trainer_outputs(task: Task, args, out: str, trainer, carry, alphas, num_seeds: int, last_evaluation, writers,
                     summary: dict, video_episodes: int, make_videos: bool, rows: list[dict]) -> list:
    """The final outputs that need the trained carry or the last evaluation, as (name, write)
    steps of `final_outputs.write_each` (module docstring). last_evaluation: (snapshots, its
    number, env steps, its Episodes or None: repeated from the snapshots), or None."""
    samples_path = os.path.join(out, "goal_samples.npy")
    final_env_steps = rows[-1]["env_steps"] if rows else 0

    def goal_samples() -> None:
        samples = trainer.sample_goal_observations(carry, runtime.raw_key(args.seed + 1), task.num_goal_samples)
        np.save(samples_path, np.asarray(samples))

    def final_goal_set() -> None:
        summary["final_goal_set"] = final_outputs.final_goal_set_evaluation(
            trainer, last_evaluation[0], task.final_goal_set, task.headline_metric, alphas)
        summary["final_goal_set"]["goals"] = task.final_goal_set_note
        write_json(os.path.join(out, "summary.json"), summary)

    def final_videos() -> None:
        snapshots, index, env_steps, episodes = last_evaluation
        if episodes is None:
            episodes = trainer.evaluate(snapshots, learner.own_evaluation(trainer.spec, index))
        _, reached = write_evaluation_videos(episodes, os.path.join(out, "videos", "final"), video_episodes,
                                             task.headline_metric, writers, env_steps, alphas)
        plots.save_reached_goals(os.path.join(out, "reached_goals.npz"), **reached,
                                 metric_name=task.headline_metric, alphas=alphas, env_steps=env_steps)

    def goal_sample_images() -> None:
        samples = np.load(samples_path)
        for a in range(len(alphas)):
            for s in range(num_seeds):
                writers.image(a, s, "goal_samples", goal_grid(samples[a, s]), final_env_steps)

    steps = [("goal_samples.npy", goal_samples)]
    if any(name in carry.runs.baseline for name in final_outputs.METHOD_GOAL_STATES):  # GAN, DISCERN goals
        steps.append((final_outputs.METHOD_GOALS_FILE, lambda: final_outputs.save_method_goals(
            os.path.join(out, final_outputs.METHOD_GOALS_FILE), carry.runs.baseline, task.num_goal_samples)))
    if task.final_goal_set is not None and last_evaluation is not None:
        steps.append(("the final goal set's evaluation (summary.json final_goal_set)", final_goal_set))
    if make_videos and last_evaluation is not None:
        steps.append(("videos/final and reached_goals.npz", final_videos))
    if make_videos:
        steps.append(("TensorBoard goal-sample images", goal_sample_images))
    return steps


def main(build_task: Callable[[argparse.Namespace], Task], args: argparse.Namespace) -> dict:
    """Configure JAX, build the task from the parsed arguments, run it. SIGINT / SIGTERM while
    the task is built end the process at once (nothing is written yet); `run` says the rest."""
    name = getattr(args, "task", None) or "run"
    with StopSignals(report=lambda line: print(f"[{name}] {line}", flush=True)) as stop:
        stop.at_once(lambda signal: f"stopped by {signal} while building the task; nothing was written")
        settings = runtime.configure_jax(args.matmul_precision)
        try:
            task = build_task(args)
        except ValueError as error:
            raise SystemExit(f"invalid configuration: {error}") from None
        return run(task, args, settings, stop)
