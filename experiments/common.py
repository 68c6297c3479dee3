"""Shared host loop of the Skew-Fit RL experiments (door, pusher, pickup, pointmass).

A task module builds a `Task` (env, observation model, learner / SAC configs, evaluation
goals, plots) from the parsed arguments and calls `main(...)`. This module owns the
command line, the host loop and the outputs:

    python -m experiments.<task> --out DIR [--preset paper|quick] [--seeds N]
                                 [--alpha A [A ...]] [--env-steps N] [--resume DIR]
                                 [--protocol paper|release ...]   (image tasks: experiments.protocol)

Every (alpha, seed) run trains in ONE jitted program (`skewfit_jax.learner`); the host
calls it once per evaluation period ("chunk") and only logs, plots and checkpoints.
Writes to DIR:
    args.json          the arguments (what --resume re-reads)
    metrics.jsonl      one line per chunk and run: chunk, env_steps, seed, alpha, evaluated,
                       every evaluation metric (chunks after the pre-collection) and the
                       chunk's mean training and exploration metrics (train/...)
    summary.json       final metrics per alpha and seed, wall and compile time, configs
    learning_curve.png headline metric vs env steps, mean ± std over seeds, a line per alpha
    eval_metrics.png   every evaluation metric, same layout
    goal_samples.png   goals sampled from each alpha's final p_phi (paper Figs. 11-13)
    exploration_pickups.png  cumulative pickups during exploration (Pickup; paper Fig. 5)
    goal_samples.npy   those samples, [A, S, n, *obs] (summary.json and this come first)
    checkpoints/       the whole carry (orbax), every --checkpoint-every chunks, at the
                       end and on Ctrl-C; `--resume DIR` continues bit-identically
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from skewfit_jax import checkpoint, learner, learner_config, replay, runtime
from skewfit_jax.learner_config import LearnerConfig
from skewfit_jax.observation_models import ObservationModel
from skewfit_jax.sac import SACConfig


@dataclasses.dataclass
class Task:
    """What a task module provides. total_env_steps: per run; a multiple of the env steps
    of one chunk. headline_metric: an evaluation metric name (e.g. "final_puck_distance")."""

    name: str
    env: Any
    model: ObservationModel
    learner_config: LearnerConfig
    sac_config: SACConfig
    eval_goals: Any
    total_env_steps: int
    headline_metric: str
    plot_goal_samples: Callable[[str, np.ndarray, list[float]], None]
    buffer_metrics: Callable | None = None
    eval_goal_sampler: Callable | None = None
    num_goal_samples: int = 16
    protocol: dict | None = None
    notes: dict = dataclasses.field(default_factory=dict)


PRESET_SEEDS = {"paper": 3, "quick": 2}


def build_parser(task_name: str, description: str, default_alphas: list[float]) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m experiments.{task_name}", description=description,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", help="output directory (required unless --resume)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its newest checkpoint "
                   "(its args.json fixes every other option)")
    p.add_argument("--preset", choices=["paper", "quick"], default="paper",
                   help="paper: the paper's settings (SPEC §1.6); quick: CPU-sized (minutes on 2 cores)")
    p.add_argument("--seeds", type=int, default=None, help=f"seeds per alpha (default {PRESET_SEEDS})")
    p.add_argument("--alpha", type=float, nargs="+", default=default_alphas,
                   help="skew exponents in [-1, 0], one program trains all; 0 = RIG / MLE")
    p.add_argument("--env-steps", type=int, default=None, help="env steps per run (overrides the preset)")
    p.add_argument("--num-envs", type=int, default=None, help="parallel exploration envs per run (overrides)")
    p.add_argument("--iterations-per-eval", type=int, default=None, help="iterations per evaluation (overrides)")
    p.add_argument("--checkpoint-every", type=int, default=None, help="checkpoint every this many chunks "
                   "(default: 50 for paper, 1 for quick)")
    p.add_argument("--seed", type=int, default=0, help="base PRNG seed")
    p.add_argument("--matmul-precision", default="highest", choices=list(runtime.MATMUL_PRECISIONS))
    return p


def add_image_task_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The conv-VAE options and the protocol switch of the image tasks (door, pusher, pickup)."""
    from experiments import protocol
    from skewfit_jax import vae_conv

    parser.add_argument("--vae-loss", default="release_as_run", choices=list(vae_conv.LOSS_CONVENTIONS),
                        help="VAE likelihood convention (skewfit_jax/vae_conv.py): release_as_run = what the "
                             "release computed on PyTorch 0.4.1 (squared error summed over batch and pixels); "
                             "per_pixel_mean = the release's code as it reads today (collapses at beta 20)")
    parser.add_argument("--beta", type=float, default=None, help="VAE KL weight (default: the task's, SPEC §1.6)")
    protocol.add_protocol_arguments(parser)
    parser.add_argument("--vae-conv-implementation", default="matmul", choices=list(vae_conv.CONV_IMPLEMENTATIONS),
                        help="matmul (default: strided slices + matrix products, skewfit_jax/conv_layers.py) or "
                             "lax (flax nn.Conv / nn.ConvTranspose: cuDNN grouped convs under the runs' vmap); "
                             "the same function and parameters")
    return parser


def parse_args(parser: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    args = parser.parse_args(argv)
    if args.resume:
        path = os.path.join(args.resume, "args.json")
        if not os.path.isfile(path):
            parser.error(f"--resume {args.resume}: {path} does not exist")
        with open(path) as f:
            saved = json.load(f)
        resume_dir = args.resume
        args = argparse.Namespace(**saved)
        args.out, args.resume = resume_dir, resume_dir
        return args
    if not args.out:
        parser.error("--out DIR is required (or --resume DIR)")
    if args.seeds is None:
        args.seeds = PRESET_SEEDS[args.preset]
    if args.seeds < 1:
        parser.error(f"--seeds={args.seeds} must be >= 1")
    if len(set(args.alpha)) != len(args.alpha):
        parser.error(f"--alpha={args.alpha} has duplicates")
    for alpha in args.alpha:
        if not -1.0 <= alpha <= 0.0:
            parser.error(f"--alpha contains {alpha}, outside the allowed range [-1, 0]")
    for name in ("env_steps", "num_envs", "iterations_per_eval", "checkpoint_every"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')}={value} must be >= 1")
    return args


def override_learner_config(config: LearnerConfig, args) -> LearnerConfig:
    """Apply --num-envs / --iterations-per-eval (validated again by LearnerConfig)."""
    changes = {}
    if args.num_envs is not None:
        changes["num_envs"] = args.num_envs
    if args.iterations_per_eval is not None:
        changes["iterations_per_evaluation"] = args.iterations_per_eval
    try:
        return dataclasses.replace(config, **changes)
    except ValueError as error:
        raise SystemExit(f"invalid configuration: {error}") from None


# ----------------------------------------------------------------------------- host loop


def _jsonable(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, (np.integer, int, bool, str)) or value is None:
        return value.item() if isinstance(value, np.generic) else value
    return repr(value)


def _rows(chunk: int, env_steps: int, alphas, num_seeds: int, evaluation: dict | None, train: dict) -> list[dict]:
    """One row per run; `evaluated` False (and no evaluation fields) for a pre-collection chunk."""
    rows = []
    for a, alpha in enumerate(alphas):
        for s in range(num_seeds):
            row = {"chunk": chunk, "env_steps": env_steps, "seed": s, "alpha": alpha,
                   "evaluated": evaluation is not None}
            row.update({name: _jsonable(float(v[a, s])) for name, v in sorted((evaluation or {}).items())})
            row.update({f"train/{name}": _jsonable(float(v[a, s])) for name, v in sorted(train.items())})
            rows.append(row)
    return rows


def _append_rows(path: str, rows: list[dict]) -> None:
    with open(path, "a") as f:
        f.write("".join(json.dumps(row) + "\n" for row in rows))


def _read_rows(path: str) -> list[dict]:
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _check_finite(train: dict, chunk: int, fewest_valid_slots: float | None = None) -> None:
    if fewest_valid_slots is not None and fewest_valid_slots < 1:
        raise FloatingPointError(f"chunk {chunk}: a skew refresh found no valid slot (the skewed distribution "
                                 "is empty); its weights must not be used")
    bad = train.get("skew_nonfinite_log_density")
    if bad is not None and np.nan_to_num(bad).max() > 0:
        raise FloatingPointError(f"chunk {chunk}: {np.nan_to_num(bad).max():.0f} non-finite log-densities in the "
                                 "skew refresh: the VAE diverged")
    for name in ("sac_q_loss", "vae_loss"):
        values = train.get(name)
        if values is not None and np.any(np.isinf(values)):
            raise FloatingPointError(f"chunk {chunk}: {name} is infinite: {values.tolist()}")


def _carry_is_alive(carry) -> bool:
    return not any(getattr(leaf, "is_deleted", lambda: False)() for leaf in jax.tree.leaves(carry))


def _format_eval(evaluation: dict, name: str, alphas) -> str:
    values = evaluation[name]
    return ", ".join(f"α={alpha:g} {values[a].mean():.4f}±{values[a].std():.4f}" for a, alpha in enumerate(alphas))


def refuse_to_overwrite_a_run(out: str) -> None:
    """A fresh run into a DIR that already holds a run's checkpoints stops at once (not at
    its first save, minutes later) and says how to continue or where to go instead."""
    step = checkpoint.latest_step(os.path.join(out, "checkpoints"))
    if step is not None:
        raise SystemExit(f"--out {out} already holds a run (checkpoint after {step} chunks in "
                         f"{os.path.join(out, 'checkpoints')}): continue it with --resume {out}, or pass "
                         f"another --out, or delete that directory first")


def run(task: Task, args, settings: dict) -> dict:
    """The host loop; returns the summary dict (also written to summary.json).
    `settings`: what `runtime.configure_jax` returned (call it before building the task)."""
    out = args.out
    resuming = bool(args.resume)
    if not resuming:
        refuse_to_overwrite_a_run(out)
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "args.json"), "w") as f:
            json.dump(vars(args), f, indent=2)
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
    checkpoint_every = args.checkpoint_every or (1 if args.preset == "quick" else 50)
    checkpoint_dir = os.path.join(out, "checkpoints")
    metrics_path = os.path.join(out, "metrics.jsonl")
    tag = f"[{task.name}]"

    trainer = learner.make_train(config, task.env, task.model, task.sac_config, task.eval_goals, alphas,
                                 buffer_metrics=task.buffer_metrics, eval_goal_sampler=task.eval_goal_sampler)
    buffer_bytes = replay.replay_memory_bytes(trainer.replay_config)
    print(f"{tag} preset={args.preset} alphas={alphas} seeds={num_seeds} env_steps/run={task.total_env_steps} "
          f"({num_chunks} chunks of {steps_per_chunk}) E={config.num_envs} backend={settings['backend']}", flush=True)
    print(f"{tag} replay buffer: {buffer_bytes / 2**20:.1f} MiB per run × {num_runs} runs = "
          f"{buffer_bytes * num_runs / 2**30:.3f} GiB ({config.replay_capacity} slots of "
          f"{trainer.replay_config.image_shape} {trainer.replay_config.observation_dtype})", flush=True)

    init_key = jax.random.PRNGKey(args.seed)
    start_chunk, wall_before = 0, 0.0
    if resuming:
        step = checkpoint.latest_step(checkpoint_dir)
        if step is None:
            raise SystemExit(f"--resume {out}: no checkpoint in {checkpoint_dir}")
        target = jax.eval_shape(lambda key: trainer.init(key, num_seeds), init_key)
        carry, metadata = checkpoint.restore_checkpoint(checkpoint_dir, step, target)
        start_chunk, wall_before = int(metadata["completed_chunks"]), float(metadata["wall_seconds"])
        kept = [row for row in _read_rows(metrics_path) if row["chunk"] <= start_chunk]
        with open(metrics_path, "w") as f:
            f.write("".join(json.dumps(row) + "\n" for row in kept))
        print(f"{tag} resumed from {checkpoint_dir}/{step}: {start_chunk}/{num_chunks} chunks done", flush=True)
    else:
        carry = trainer.init(init_key, num_seeds)
        if os.path.exists(metrics_path):
            os.remove(metrics_path)

    t_compile = time.perf_counter()
    run_chunk = trainer.run_chunk.lower(carry).compile()
    # The untrained policy is evaluated at env step 0 (chunk 0), unless a pre-collection comes
    # first: its last chunk's evaluation (nothing trained yet) is the untrained one then.
    evaluate_untrained = not resuming and config.pre_collection_env_steps == 0
    evaluate = trainer.evaluate.lower(carry).compile() if evaluate_untrained else None
    compile_seconds = time.perf_counter() - t_compile
    print(f"{tag} compiled in {compile_seconds:.1f}s", flush=True)

    t_start = time.perf_counter()
    if evaluate_untrained:
        carry, evaluation = evaluate(carry)
        evaluation = {k: np.asarray(v) for k, v in jax.device_get(evaluation).items()}
        _append_rows(metrics_path, _rows(0, 0, alphas, num_seeds, evaluation, {}))
        print(f"{tag} untrained policy: {task.headline_metric} {_format_eval(evaluation, task.headline_metric, alphas)}",
              flush=True)

    def save(completed_chunks: int) -> None:
        wall = wall_before + time.perf_counter() - t_start
        checkpoint.save_checkpoint(checkpoint_dir, completed_chunks, carry,
                                   {"completed_chunks": completed_chunks, "wall_seconds": wall,
                                    "env_steps": completed_chunks * steps_per_chunk}, keep=2)

    def record(chunk_index: int, outputs) -> tuple[dict | None, int]:
        """Write the chunk's rows; returns (evaluation or None, SAC updates per run in the chunk)."""
        train, evaluation = learner.summarise_chunk(outputs)
        valid_slots = np.asarray(jax.device_get(outputs.iteration_metrics["skew_valid_slots"]))
        skewed = np.asarray(jax.device_get(outputs.phase_flags["skew"]), bool)
        measured = valid_slots[skewed][np.isfinite(valid_slots[skewed])]
        _check_finite(train, chunk_index + 1, float(measured.min()) if measured.size else None)
        env_steps = int(outputs.clock.env_steps)
        _append_rows(metrics_path, _rows(chunk_index + 1, env_steps, alphas, num_seeds, evaluation, train))
        return evaluation, int(np.sum(jax.device_get(outputs.phase_flags["sac"]))) * config.sac_updates_per_iteration

    pending = None
    completed = start_chunk
    last_saved = start_chunk if resuming else None
    chunk_start_time = time.perf_counter()
    try:
        for chunk_index in range(start_chunk, num_chunks):
            carry, outputs = run_chunk(carry)
            pending = (chunk_index, outputs)
            evaluation, sac_updates = record(chunk_index, outputs)
            pending = None
            completed = chunk_index + 1
            now = time.perf_counter()
            chunk_seconds, chunk_start_time = now - chunk_start_time, now
            elapsed = now - t_start
            done_here = completed - start_chunk
            eta = elapsed / done_here * (num_chunks - completed)
            throughput = steps_per_chunk * num_runs / chunk_seconds
            headline = ("pre-collection (no training, no evaluation)" if evaluation is None else
                        f"{task.headline_metric}: {_format_eval(evaluation, task.headline_metric, alphas)}")
            print(f"{tag} chunk {completed}/{num_chunks} env steps {completed * steps_per_chunk}/{task.total_env_steps}"
                  f" | {headline}"
                  f" | {throughput:,.0f} env steps/s ({num_runs} runs), "
                  f"{sac_updates * num_runs / chunk_seconds:,.0f} SAC updates/s"
                  f" | elapsed {elapsed:.0f}s eta {eta:.0f}s", flush=True)
            if completed % checkpoint_every == 0 or completed == num_chunks:
                save(completed)
                last_saved = completed
    except KeyboardInterrupt:
        print(f"\n{tag} interrupted", flush=True)
        if pending is not None:
            record(*pending)
            completed = pending[0] + 1
        if _carry_is_alive(carry) and last_saved != completed:
            save(completed)
            print(f"{tag} saved the carry after {completed} chunks to {checkpoint_dir}; "
                  f"continue with --resume {out}", flush=True)
        elif not _carry_is_alive(carry):
            print(f"{tag} the carry was consumed by an unfinished call; the newest checkpoint "
                  f"({last_saved} chunks) is in {checkpoint_dir}", flush=True)
        raise SystemExit(130)
    wall_seconds = wall_before + time.perf_counter() - t_start

    rows = _read_rows(metrics_path)
    summary = make_summary(task, args, rows, alphas, num_seeds, wall_seconds, compile_seconds, settings,
                           buffer_bytes, trainer)
    with open(os.path.join(out, "summary.json"), "w") as f:  # before the plots: results survive a plot error
        json.dump(summary, f, indent=2)
    samples = trainer.sample_goal_observations(carry, jax.random.PRNGKey(args.seed + 1), task.num_goal_samples)
    np.save(os.path.join(out, "goal_samples.npy"), np.asarray(samples))
    plot_curves(out, task, rows, alphas)
    task.plot_goal_samples(os.path.join(out, "goal_samples.png"), np.asarray(samples), alphas)
    if any("train/exploration_final_episode_pickup" in row for row in rows):
        plot_exploration_pickups(os.path.join(out, "exploration_pickups.png"), rows, alphas,
                                 config.iterations_per_evaluation)
    print(f"{tag} final {task.headline_metric}: "
          + ", ".join(f"α={k} {v['mean']:.4f}±{v['std']:.4f}" for k, v in summary["final_headline"].items())
          + f" | wall {wall_seconds:.1f}s + compile {compile_seconds:.1f}s | wrote {out}", flush=True)
    return summary


def make_summary(task: Task, args, rows, alphas, num_seeds, wall_seconds, compile_seconds, settings, buffer_bytes,
                 trainer) -> dict:
    last_chunk = max(row["chunk"] for row in rows if row.get("evaluated", True))
    final = [row for row in rows if row["chunk"] == last_chunk]
    eval_names = sorted(k for k in final[0] if k.startswith("final_") or k.startswith("buffer_"))
    per_run = {}
    for row in final:
        per_run.setdefault(f"{row['alpha']:g}", {})[str(row["seed"])] = {k: row[k] for k in eval_names}
    headline = {}
    for alpha in alphas:
        values = np.array([row[task.headline_metric] for row in final if row["alpha"] == alpha], np.float64)
        headline[f"{alpha:g}"] = {"mean": float(values.mean()), "std": float(values.std()), "per_seed": values.tolist()}
    first_evaluated = min(row["chunk"] for row in rows if row.get("evaluated", True))
    untrained = [row for row in rows if row["chunk"] == first_evaluated]
    return {
        "task": task.name,
        "preset": args.preset,
        "headline_metric": task.headline_metric,
        "env_steps_per_run": final[0]["env_steps"],
        "final_headline": headline,
        "untrained_headline": {f"{alpha:g}": float(np.mean([r[task.headline_metric] for r in untrained
                                                            if r["alpha"] == alpha])) for alpha in alphas}
        if untrained else None,
        "final_metrics": per_run,
        "alphas": alphas,
        "seeds": num_seeds,
        "wall_seconds": wall_seconds,
        "compile_seconds": compile_seconds,
        "replay_bytes_per_run": buffer_bytes,
        "runtime": settings,
        "args": vars(args),
        "learner_config": _jsonable(task.learner_config),
        "sac_config": _jsonable(task.sac_config),
        "observation_model": task.model.name,
        "protocol": task.protocol,
        "env_config": _jsonable(task.env.config),
        "notes": task.notes,
    }


# ----------------------------------------------------------------------------- plots


def _alpha_label(alpha: float) -> str:
    return "RIG / MLE (α=0)" if alpha == 0.0 else f"Skew-Fit (α={alpha:g})"


def plot_curves(out: str, task: Task, rows: list[dict], alphas) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted(k for k in rows[0] if k.startswith("final_") or k.startswith("buffer_"))

    def draw(ax, name):
        for alpha in alphas:
            mine = [r for r in rows if r["alpha"] == alpha and r.get(name) is not None]
            steps = sorted({r["env_steps"] for r in mine})
            values = np.array([[r[name] for r in mine if r["env_steps"] == s] for s in steps], np.float64)
            mean, std = values.mean(1), values.std(1)
            ax.plot(steps, mean, label=_alpha_label(alpha))
            ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
        ax.set_xlabel("env steps")
        ax.set_ylabel(name)

    fig, ax = plt.subplots(figsize=(5.5, 4))
    draw(ax, task.headline_metric)
    ax.set_title(f"{task.name}: {task.headline_metric}\n(mean ± std over seeds)", fontsize=10)
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out, "learning_curve.png"), dpi=120)
    plt.close(fig)

    cols = min(3, len(names))
    rows_n = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.5 * cols, 3.4 * rows_n), squeeze=False)
    for ax, name in zip(axes.flat, names):
        draw(ax, name)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "eval_metrics.png"), dpi=110)
    plt.close(fig)


def cumulative_exploration_pickups(rows: list[dict], alpha: float, iterations_per_chunk: int):
    """(env steps [T], pickups [S, T]): exploration episodes with the object lifted, summed
    over the chunks so far (paper Fig. 5), per seed."""
    mine = [r for r in rows if r["alpha"] == alpha and r.get("train/exploration_final_episode_pickup") is not None]
    steps = sorted({r["env_steps"] for r in mine})
    seeds = sorted({r["seed"] for r in mine})
    per_chunk = np.array([[next(r["train/exploration_final_episode_pickup"] * r["train/exploration_episodes"]
                                * iterations_per_chunk for r in mine if r["env_steps"] == s and r["seed"] == seed)
                           for s in steps] for seed in seeds])
    return np.array(steps), np.cumsum(per_chunk, axis=1)


def plot_exploration_pickups(path: str, rows: list[dict], alphas, iterations_per_chunk: int) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for alpha in alphas:
        steps, pickups = cumulative_exploration_pickups(rows, alpha, iterations_per_chunk)
        mean, std = pickups.mean(0), pickups.std(0)
        ax.plot(steps, mean, label=_alpha_label(alpha))
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("env steps")
    ax.set_ylabel("cumulative pickups during exploration")
    ax.set_title("exploration episodes with the object lifted (paper Fig. 5)\n(mean ± std over seeds)", fontsize=10)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_image_goal_samples(path: str, samples: np.ndarray, alphas) -> None:
    """samples [A, S, n, 48, 48, 3] uint8 -> one row of seed-0 samples per alpha."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    num = samples.shape[2]
    fig, axes = plt.subplots(len(alphas), num, figsize=(0.9 * num, 1.0 * len(alphas) + 0.3), squeeze=False)
    for a, alpha in enumerate(alphas):
        for j in range(num):
            axes[a, j].imshow(samples[a, 0, j])
            axes[a, j].set_xticks([])
            axes[a, j].set_yticks([])
        axes[a, 0].set_ylabel(f"α={alpha:g}", fontsize=8)
    fig.suptitle("goals sampled from p_phi (decoded z ~ N(0, I)), seed 0", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(build_task: Callable[[argparse.Namespace], Task], parser: argparse.ArgumentParser, argv=None) -> dict:
    args = parse_args(parser, argv)
    settings = runtime.configure_jax(args.matmul_precision)
    try:
        task = build_task(args)
    except ValueError as error:
        raise SystemExit(f"invalid configuration: {error}") from None
    return run(task, args, settings)


# ----------------------------------------------------------------------------- image tasks


@dataclasses.dataclass(frozen=True)
class ImageTaskSettings:
    """The paper's per-task settings (SPEC §1.6) that an image task module supplies."""

    name: str
    episode_length: int
    beta: float
    latent_dim: int
    alpha: float
    vae_schedule_number: int
    goal_source: str
    epochs: int
    headline_metric: str
    release_eval_episodes: int = 10
    release_eval_goals: str = "sample"  # "sample" from a presampled set, or "fresh" from the env
    release_eval_set_size: int = 1000


FIXED_EVAL_EPISODES = {"paper": 10, "quick": 4}
FIXED_EVAL_SET_SIZE = 100


def image_task_configs(settings: ImageTaskSettings, preset: str, num_envs: int | None, protocol_settings=None):
    """(LearnerConfig, SACConfig, density options, total_env_steps) for a preset and protocol.

    paper: 1 env, an iteration = one epoch (500 exploration steps), evaluation every epoch,
      SAC 400-300 / batch 1024 / 2 updates per step / first update after 10K steps, VAE
      batch 128 on the protocol's schedule, replay 100K, density K = 10, `epochs` × 500 env
      steps after the protocol's pre-collection.
    quick: CPU-sized smoke run: 2 envs (Door: 5 envs of one 100-step episode), one
      500-step iteration per evaluation, 3,000 env steps, SAC 64-64 / batch 64 / 1 update
      per step / first update after 1,000 steps, VAE batch 32 with 60 MLE batches for 2
      epochs then 25 skewed batches, replay 4,000, density K = 2. The release's timeline
      shrinks with it: 500 pre-collection steps, skewed weights from epoch 4.
    Evaluation "fixed": `FIXED_EVAL_EPISODES` episodes on envs of their own over 100 goals in
    turn; "release": the task's release protocol (`ImageTaskSettings.release_eval_*`), on
    the exploration envs for a reset-free task.
    """
    from experiments import protocol as protocol_lib

    protocol_settings = protocol_settings or protocol_lib.PAPER
    horizon = settings.episode_length
    if preset == "paper":
        envs = num_envs or 1
        episodes = max(1, 500 // (envs * horizon))
        pre_collection = protocol_settings.pre_collection_steps
        if protocol_settings.vae_schedule == "release":
            schedule = learner_config.release_schedule(settings.name)
        else:
            schedule = learner_config.paper_schedule(settings.vae_schedule_number)
        config = LearnerConfig(
            num_envs=envs, episode_length=horizon, episodes_per_iteration=episodes, iterations_per_evaluation=1,
            replay_capacity=100_000 - 100_000 % envs, sac_batch_size=1024, sac_updates_per_env_step=2,
            sac_updates_per_block=100, min_env_steps_before_training=10_000, goal_source=settings.goal_source,
            vae_batch_size=128, vae_schedule=schedule, num_eval_envs=FIXED_EVAL_EPISODES["paper"],
            encode_chunk_size=1024, pre_collection_env_steps=pre_collection)
        sac_config = SACConfig()
        density = {"num_latent_samples": 10, "density_chunk_size": 1024}
        total = pre_collection + settings.epochs * 500
    elif preset == "quick":
        envs = num_envs or (5 if horizon == 100 else 2)
        episodes = max(1, 500 // (envs * horizon))
        pre_collection = 500 if protocol_settings.pre_collection_steps else 0
        schedule = learner_config.VAESchedule(epoch_env_steps=500, mle_epochs=2, mle_batches=60, skew_batches=25)
        if protocol_settings.vae_schedule == "release":
            schedule = dataclasses.replace(schedule, skew_start_epoch=4, slow_epoch_phase=1)
        config = LearnerConfig(
            num_envs=envs, episode_length=horizon, episodes_per_iteration=episodes, iterations_per_evaluation=1,
            replay_capacity=4_000 - 4_000 % envs, sac_batch_size=64, sac_updates_per_env_step=1,
            sac_updates_per_block=100, min_env_steps_before_training=1_000, goal_source=settings.goal_source,
            vae_batch_size=32, vae_schedule=schedule, num_eval_envs=FIXED_EVAL_EPISODES["quick"],
            encode_chunk_size=256, pre_collection_env_steps=pre_collection)
        sac_config = SACConfig(policy_hidden_sizes=(64, 64), q_hidden_sizes=(64, 64))
        density = {"num_latent_samples": 2, "density_chunk_size": 256}
        total = pre_collection + 3_000
    else:
        raise ValueError(f"preset={preset!r} must be 'paper' or 'quick'")
    config = dataclasses.replace(config, relabel_goal_source=protocol_settings.relabel_goals,
                                 rollout_goal_images=protocol_settings.rollout_goal_images)
    if protocol_settings.evaluation == "release":
        on_exploration = settings.name == "door"  # reset-free: the release evaluates on the exploration env
        episodes_per_eval = settings.release_eval_episodes
        if on_exploration:  # whole rounds of one episode per exploration env
            episodes_per_eval = int(math.ceil(episodes_per_eval / config.num_envs)) * config.num_envs
        config = dataclasses.replace(config, num_eval_envs=episodes_per_eval, eval_on_exploration_envs=on_exploration,
                                     eval_goal_order=settings.release_eval_goals)
    sac_config = dataclasses.replace(sac_config, soft_target_entropy=protocol_settings.soft_target_entropy == "on")
    density["density_estimator"] = protocol_settings.density_estimator
    return config, sac_config, density, total


def build_image_task(settings: ImageTaskSettings, env_class, env_config_class, args) -> Task:
    from experiments import protocol as protocol_lib
    from skewfit_jax import observation_models, vae_conv
    from skewfit_jax.eval_goals import make_eval_goal_set

    protocol_settings = protocol_lib.resolve(args)
    config, sac_config, density, total_env_steps = image_task_configs(settings, args.preset, args.num_envs,
                                                                      protocol_settings)
    if getattr(args, "pre_collection_steps", None) is not None:  # an explicit flag wins over the preset's scaling
        total_env_steps += args.pre_collection_steps - config.pre_collection_env_steps
        config = dataclasses.replace(config, pre_collection_env_steps=args.pre_collection_steps)
    config = override_learner_config(config, args)
    env = env_class(env_config_class(episode_length=config.episode_length))
    beta = settings.beta if getattr(args, "beta", None) is None else args.beta
    loss_convention = getattr(args, "vae_loss", "release_as_run")
    vae_config = vae_conv.ConvVAEConfig(latent_dim=settings.latent_dim, beta=beta, loss_convention=loss_convention,
                                        decoder_output=protocol_settings.vae_decoder_output,
                                        conv_implementation=getattr(args, "vae_conv_implementation", "matmul"))
    model = observation_models.make_conv_observation_model(vae_config, **density)
    eval_goal_sampler = None
    if config.eval_goal_order == "fresh":
        eval_goal_sampler = env.sample_goal
        eval_set_size = 1
        eval_note = f"{config.num_eval_envs} fresh goals per evaluation from the env's goal sampler"
    elif config.eval_goal_order == "sample":
        eval_set_size = settings.release_eval_set_size if args.preset == "paper" else FIXED_EVAL_SET_SIZE
        eval_note = (f"{config.num_eval_envs} goals per evaluation drawn with replacement from {eval_set_size} "
                     f"presampled{', on the exploration envs' if config.eval_on_exploration_envs else ''}")
    else:
        eval_set_size = FIXED_EVAL_SET_SIZE
        eval_note = f"{eval_set_size} goals from the env's evaluation sampler, cycled {config.num_eval_envs} per evaluation"
    eval_goals = make_eval_goal_set(env, jax.random.PRNGKey(10_000 + args.seed), eval_set_size)
    return Task(
        name=settings.name, env=env, model=model, learner_config=config, sac_config=sac_config,
        eval_goals=eval_goals, total_env_steps=args.env_steps or total_env_steps,
        headline_metric=settings.headline_metric, plot_goal_samples=plot_image_goal_samples,
        eval_goal_sampler=eval_goal_sampler,
        protocol={**protocol_lib.as_record(protocol_settings, args),
                  "pre_collection_steps": config.pre_collection_env_steps},
        notes={"paper_settings": _jsonable(settings), "vae_config": _jsonable(vae_config), "density": density,
               "vae_loss_convention": loss_convention, "eval_goals": eval_note},
    )
