"""Evaluate the policies of a run folder from its exports, on any machine.

    python -m experiments.evaluate RUN_DIR [--checkpoint CHUNK] [--episodes N]
                                   [--goals eval|uniform|reach|grid] [--grid-cells 20] [--video] [--out DIR]

Loads every run's policy and VAE from RUN_DIR/exports (written before each evaluation; a run
trained on a GPU evaluates on a CPU) and the task's settings from RUN_DIR/args.json.

- Without --episodes and with --goals eval: repeats that chunk's evaluation of the run
  itself (the same goals, start states and deterministic policy) and compares every
  metric with the run's metrics.jsonl row (`buffer_*` metrics describe the replay buffer,
  which exports do not hold, and are left out). The repeat runs the program the run
  evaluated with (`learner.evaluate`), so on the same backend it repeats bit for bit; the
  differences are printed either way.
- With --episodes N: N episodes per run from fresh envs (episode i's reset from
  fold_in(key of --seed, i)), towards the first N goals of
  the task's evaluation set (cycled; fresh goals of its sampler where the run drew fresh
  ones, as Pusher's release evaluation does) or, with --goals uniform, goals drawn from the
  task's goal space, or with --goals reach, goals only the hand has to reach (the object as
  a fresh env starts: Door's door closed; envs with `sample_reach_goal`), which tells
  whether a policy can reach at all when nothing else has to move.
- With --goals grid (tasks whose env has a `goal_grid`: the point-mass): one episode per
  valid cell of a --grid-cells x --grid-cells grid over the arena, towards the cell's
  centre, from fresh envs; heatmap.npz holds the final distance per run and cell (NaN
  outside the valid set) and heatmap.png draws its mean over seeds per alpha (paper Fig. 9b).

Writes metrics.json (means and per-episode values per run) and, with --video, one video
per run (`experiments.runner.videos`) to --out (default RUN_DIR/evaluations/<chunk>_<goals>_<N>).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys

GOAL_CHOICES = ("eval", "uniform", "reach", "grid")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder (args.json, exports/)")
    p.add_argument("--checkpoint", type=int, default=None, metavar="CHUNK",
                   help="the export after this chunk (default: the newest; RUN_DIR/exports lists them)")
    p.add_argument("--episodes", type=int, default=None, metavar="N",
                   help="N episodes per run from fresh envs (default: repeat the run's own evaluation)")
    p.add_argument("--goals", choices=GOAL_CHOICES, default="eval",
                   help="eval: the task's evaluation goals; uniform: goals drawn from the task's goal space; "
                        "reach: goals only the hand has to reach (Door: the door closed); "
                        "grid: a goal at the centre of every valid cell of a grid (point-mass: Fig. 9b)")
    p.add_argument("--grid-cells", type=int, default=20, metavar="N",
                   help="cells per side of the --goals grid grid (divisible by 4, 4..100; default 20)")
    p.add_argument("--video", action="store_true", help="also write one video per run")
    p.add_argument("--video-episodes", type=int, default=2, metavar="K", help="episodes per video (2)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the fresh envs and uniform goals")
    p.add_argument("--out", default=None, help="output folder (new or empty)")
    return p


def parse_args(argv=None) -> tuple[argparse.Namespace, argparse.Namespace]:
    """(evaluate's arguments, the run's saved arguments); refuses before JAX is imported."""
    parser = build_parser()
    args = parser.parse_args(argv)
    path = os.path.join(args.run_dir, "args.json")
    if not os.path.isfile(path):
        parser.error(f"RUN_DIR={args.run_dir}: {path} does not exist (not a run folder)")
    with open(path) as f:
        saved = argparse.Namespace(**json.load(f))
    if getattr(saved, "task", None) is None:
        parser.error(f"RUN_DIR={args.run_dir}: args.json names no task (a run from before tasks were recorded)")
    if args.episodes is not None and args.episodes < 1:
        parser.error(f"--episodes={args.episodes} must be >= 1")
    if args.episodes is None and args.goals in ("uniform", "reach"):
        parser.error(f"--goals {args.goals} needs --episodes N (the run's own evaluation uses its evaluation goals)")
    if args.goals == "grid" and args.episodes is not None:
        parser.error(f"--episodes={args.episodes} with --goals grid: the grid sets the episodes (one per valid cell)")
    if not (4 <= args.grid_cells <= 100 and args.grid_cells % 4 == 0):
        parser.error(f"--grid-cells={args.grid_cells} must be divisible by 4 and in [4, 100]")
    if args.video_episodes < 1:
        parser.error(f"--video-episodes={args.video_episodes} must be >= 1")
    if not os.path.isdir(os.path.join(args.run_dir, "exports")):
        parser.error(f"RUN_DIR={args.run_dir}: no exports/ folder (runs write one at every evaluation)")
    if args.out is not None and os.path.exists(args.out) and (not os.path.isdir(args.out) or os.listdir(args.out)):
        parser.error(f"--out {args.out} exists and is not an empty folder")
    return args, saved


# A repeat on another device (a GPU run evaluated on a CPU) is another compiled program: XLA
# fuses it differently, so a metric may differ in its last float32 places. Within this relative
# tolerance (plus REPEAT_ATOL for metrics near zero) the repeat agrees with the run.
REPEAT_RTOL = 1e-5
REPEAT_ATOL = 1e-6


def compare_with_run(means: dict, rows: list[dict], chunk: int, alphas, num_seeds: int) -> tuple[dict, bool]:
    """For each metric the largest |difference| from the run's own row of that chunk, and
    whether every metric agrees within REPEAT_RTOL · |row| + REPEAT_ATOL."""
    import numpy as np

    by_run = {(row["alpha"], row["seed"]): row for row in rows if row["chunk"] == chunk and row.get("evaluated")}
    differences, agrees = {}, True
    for name, values in means.items():
        worst = 0.0
        for a, alpha in enumerate(alphas):
            for s in range(num_seeds):
                row = by_run.get((alpha, s))
                if row is None or name not in row:
                    raise SystemExit(f"metrics.jsonl has no {name} for chunk {chunk}, alpha {alpha:g}, seed {s}")
                repeated, recorded = float(np.float32(values[a, s])), float(np.float32(row[name]))
                difference = (0.0 if np.isnan(repeated) and np.isnan(recorded) else
                              float("inf") if np.isnan(repeated) or np.isnan(recorded) else abs(repeated - recorded))
                worst = max(worst, difference)
                agrees = agrees and difference <= REPEAT_RTOL * abs(recorded) + REPEAT_ATOL
        differences[name] = worst
    return differences, agrees


def main(argv=None) -> dict:
    """Parse, then evaluate; SIGINT / SIGTERM end the process at once (exit 128 + signal) with
    one line, and an output folder this evaluation created is removed (`run_folder.StopSignals`)."""
    args, saved = parse_args(argv)
    from experiments.runner.run_folder import StopSignals

    with StopSignals(report=lambda line: print(f"[evaluate {saved.task}] {line}", flush=True)) as stop:
        stop.at_once(lambda name: f"stopped by {name} while loading the run; nothing was written")
        return evaluate(args, saved, stop)


def evaluate(args: argparse.Namespace, saved: argparse.Namespace, stop) -> dict:
    """The evaluation `main` runs (args: this module's arguments; saved: the run's args.json);
    the task's env is closed at the end (an env outside JAX releases its drivers)."""
    from experiments.runner import host_loop
    from skewfit_jax import runtime

    runtime.configure_jax(saved.matmul_precision)
    task = importlib.import_module(f"experiments.{saved.task}").build_task(saved)
    try:
        return _evaluate_task(args, saved, stop, task)
    finally:
        host_loop.close_env(task)


def _evaluate_task(args: argparse.Namespace, saved: argparse.Namespace, stop, task) -> dict:
    import shutil

    import jax
    import numpy as np

    from envs_mjx.base import index_goal
    from experiments.runner import host_loop, plots, policy_export, videos
    from experiments.runner.run_folder import read_rows
    from experiments.runner.task import jsonable
    from skewfit_jax import learner, runtime

    if args.goals == "grid" and not hasattr(task.env, "goal_grid"):
        raise SystemExit(f"--goals grid: the {saved.task} env has no goal grid (only the point-mass has one)")
    if args.video and not host_loop.observations_are_images(task.model):
        raise SystemExit(f"--video: the observations of {saved.task} are states, not images")
    if args.goals == "reach" and not hasattr(task.env, "sample_reach_goal"):
        raise SystemExit(f"--goals reach: the {saved.task} env has no reach-only goals (Door has them)")
    alphas = [float(a) for a in saved.alpha]
    trainer = host_loop.make_trainer(task, alphas)
    snapshots, metadata, chunk = policy_export.load_export(args.run_dir, trainer, saved.seeds, args.checkpoint)
    tag = f"[evaluate {saved.task}]"
    print(f"{tag} export after chunk {chunk} ({metadata['env_steps']} env steps per run), "
          f"{len(alphas)} alphas x {saved.seeds} seeds, backend {jax.default_backend()}", flush=True)

    mode = (f"{args.grid_cells}x{args.grid_cells}" if args.goals == "grid" else
            "run" if args.episodes is None else str(args.episodes))
    out = args.out or os.path.join(args.run_dir, "evaluations", f"{chunk:06d}_{args.goals}_{mode}")
    if os.path.isdir(out) and os.listdir(out):
        raise SystemExit(f"{out} already holds an evaluation: pass --out")
    created = not os.path.exists(out)
    stop.before_exit = lambda: created and shutil.rmtree(out, ignore_errors=True)
    stop.at_once(lambda name: f"stopped by {name} while evaluating; nothing was kept"
                 + (f" ({out} removed)" if created and os.path.exists(out) else ""))
    cell_ids = None
    if args.episodes is None and args.goals != "grid":
        episodes = jax.device_get(trainer.evaluate(
            snapshots, learner.own_evaluation(trainer.spec, int(metadata["evaluation_index"]))))
        means = {k: np.asarray(v) for k, v in episodes.means.items()}
        per_episode, frames, goal_images = episodes.metrics, episodes.frames, episodes.goal_observations
        rows = read_rows(os.path.join(args.run_dir, "metrics.jsonl"))
        differences, agrees = compare_with_run(means, rows, chunk, alphas, saved.seeds)
        matches = all(d == 0.0 for d in differences.values())
        listed = ", ".join(f"{k} by {v:.3g}" for k, v in differences.items() if v)
        print(f"{tag} repeated evaluation {metadata['evaluation_index']} of the run: "
              + ("identical to metrics.jsonl in every metric" if matches else
                 f"agrees with metrics.jsonl to float rounding (relative {REPEAT_RTOL:g}): {listed}" if agrees else
                 f"differs from metrics.jsonl: {listed}"), flush=True)
        comparison = {"identical_to_the_run": matches, "agrees_with_the_run": agrees,
                      "tolerance": {"rtol": REPEAT_RTOL, "atol": REPEAT_ATOL}, "largest_abs_difference": differences}
    else:
        goal_key = jax.random.fold_in(runtime.raw_key(args.seed), 1)
        if args.goals == "grid":
            goals, cell_ids = task.env.goal_grid(args.grid_cells)
        elif args.goals in ("uniform", "reach"):
            sampler = task.env.sample_goal if args.goals == "uniform" else task.env.sample_reach_goal
            goals = jax.vmap(sampler)(jax.random.split(goal_key, args.episodes))
        elif task.eval_goal_sampler is not None:  # the run drew fresh goals (Pusher's release evaluation)
            goals = jax.vmap(task.eval_goal_sampler)(jax.random.split(goal_key, args.episodes))
        else:
            goals = index_goal(task.eval_goals, np.arange(args.episodes) % task.eval_goals.image.shape[0])
        played = learner.play_fresh_episodes(trainer, snapshots, goals, runtime.raw_key(args.seed))
        frames, goal_images = played.pop("frames"), played.pop("goal_observations")
        per_episode = played
        means = {k: np.asarray(v).mean(axis=-1) for k, v in per_episode.items()}
        comparison = None

    os.makedirs(out, exist_ok=True)
    headline = task.headline_metric
    result = {
        "run_dir": args.run_dir, "task": saved.task, "chunk": chunk, "env_steps": metadata["env_steps"],
        "goals": args.goals, "episodes": args.episodes,
        "grid_cells": args.grid_cells if cell_ids is not None else None, "alphas": alphas, "seeds": saved.seeds,
        "backend": jax.default_backend(), "headline_metric": headline, "comparison": comparison,
        "means": {name: {f"{alpha:g}": np.asarray(values)[a].tolist() for a, alpha in enumerate(alphas)}
                  for name, values in means.items()},
        "per_episode": {name: {f"{alpha:g}": np.asarray(values)[a].tolist() for a, alpha in enumerate(alphas)}
                        for name, values in per_episode.items()},
    }
    with open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump(jsonable(result), f, indent=2)
    for a, alpha in enumerate(alphas):
        values = np.asarray(means[headline])[a]
        print(f"{tag} α={alpha:g}: {headline} {values.mean():.4f}±{values.std():.4f} over {saved.seeds} seeds", flush=True)
    if cell_ids is not None:
        path = os.path.join(out, "heatmap.npz")
        plots.save_goal_heatmap(path, np.asarray(per_episode[headline]), cell_ids, args.grid_cells, headline, alphas,
                                metadata["env_steps"])
        print(f"{tag} heat map of {headline} over {len(cell_ids)} goal cells -> "
              f"{plots.plot_goal_heatmap_file(path, os.path.join(out, 'heatmap.png'), getattr(saved, 'method', None) or 'skewfit')}",
              flush=True)
    if args.video:
        k = min(args.video_episodes, np.asarray(frames).shape[2])
        paths = videos.write_run_videos(out, np.asarray(frames)[:, :, :k], np.asarray(goal_images)[:, :, :k],
                                        np.asarray(per_episode[headline])[:, :, :k], headline, alphas)
        print(f"{tag} wrote {len(paths)} videos", flush=True)
    print(f"{tag} wrote {out}/metrics.json", flush=True)
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
