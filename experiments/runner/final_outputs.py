"""The end of a finished run: its derived outputs, each written on its own.

`host_loop` writes what the results are first: metrics.jsonl is complete, the final
checkpoint is on disk, and summary.json is written from the rows. Then each derived output
is one step of `write_each`, in this order:

    goal_samples.npy        goals sampled from each run's final p_phi (`Trainer.sample_goal_observations`)
    goal_samples_method.npz the goals the method proposes at the end, where it proposes its own
                            (`method_goal_samples`: the goal GAN's set, DISCERN's goal buffer)
    final goal set          every goal of a fixed set that --seed does not move, from fresh envs
                            (`final_goal_set_evaluation`; summary.json "final_goal_set")
    videos/final, reached_goals.npz   the frames of the last evaluation (image tasks)
    learning_curve.png, eval_metrics.png, goal_samples.png, reached_goals.png,
    exploration_pickups.png (`figure_outputs`: from the files above and metrics.jsonl alone)
    TensorBoard images      each run's goal samples

A step that raises is named on one line with its error and the others are still written;
the run then ends with exit status EXIT_OUTPUTS_MISSING (3) after its "done" line, so a
script sees that something was not written. `python -m experiments.plot_results RUN_DIR`
redraws a run folder's figures afterwards (`figure_outputs` again), and `--resume RUN_DIR` of
a finished run writes every output again from its final checkpoint and newest export.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np

from experiments.runner import plots

EXIT_OUTPUTS_MISSING = 3
METHOD_GOALS_FILE = "goal_samples_method.npz"
METHOD_GOAL_STATES = ("goal_gan", "goal_buffer")  # the RunState.baseline entries that hold proposed goals
FINAL_GOAL_SET_KEY = 20_000  # PRNG key of the final goal set and of its fresh envs: the same for every --seed


def write_each(outputs: Sequence[tuple[str, Callable[[], object]]], say: Callable[[str], None]) -> list[str]:
    """Call each (name, write) in turn; one that raises is said as `not written: NAME (Error:
    message)` and the rest still run. Returns those lines' "NAME (Error: message)" parts."""
    failures = []
    for name, write in outputs:
        try:
            write()
        except Exception as error:  # noqa: BLE001  one output's failure must not cost the others
            failures.append(f"{name} ({type(error).__name__}: {error})")
            say(f"not written: {failures[-1]}")
    return failures


def method_goal_samples(baseline: dict, n: int) -> dict | None:
    """The goals a comparison method proposes, from its final state (RunState.baseline, leaves
    with [A, S] axes): the first n of the goal GAN's current set (`goal_gan`.goal_observations)
    or of DISCERN's diverse goal buffer (`goal_buffer`.observations, the first .count rows
    held), as {"goals": [A, S, k, *O], "valid": [A, S, k] bool}, k = min(n, the set's size);
    None for a method without its own goals."""
    if "goal_gan" in baseline:
        goals = np.asarray(baseline["goal_gan"].goal_observations)[:, :, :n]
        valid = np.ones(goals.shape[:3], bool)
    elif "goal_buffer" in baseline:
        buffer = baseline["goal_buffer"]
        goals = np.asarray(buffer.observations)[:, :, :n]
        valid = np.arange(goals.shape[2]) < np.asarray(buffer.count)[..., None]
    else:
        return None
    return {"goals": goals, "valid": valid}


def save_method_goals(path: str, baseline: dict, n: int) -> bool:
    """`method_goal_samples` into a compressed .npz at path; False (nothing written) without any."""
    proposed = method_goal_samples(baseline, n)
    if proposed is not None:
        np.savez_compressed(path, **proposed)
    return proposed is not None


def load_method_goals(path: str) -> dict | None:
    """A `save_method_goals` file as {"goals", "valid"}; None where there is none (a method
    without its own goals, or a run folder from before the file was written)."""
    if not os.path.isfile(path):
        return None
    with np.load(path) as data:
        return {"goals": data["goals"], "valid": data["valid"]}


def figure_outputs(folder: str, task_name: str, headline_metric: str, rows: list[dict], alphas, method: str,
                   iterations_per_chunk: int, plot_goal_samples: Callable | None,
                   into: str | None = None) -> list[tuple[str, Callable]]:
    """The figures of a run folder that need only its files: (file name, write) steps for
    `write_each`, drawn into `into` (default: the folder itself). rows: every metrics.jsonl
    row (pre-collection rows hold no evaluation); plot_goal_samples(path, samples [A, S, n,
    ...], alphas, method=, [method_goals=]) draws goal_samples.npy when it exists (None: no
    goal-samples figure), with the method's own goals (METHOD_GOALS_FILE) where they exist."""
    source = lambda name: os.path.join(folder, name)  # noqa: E731
    target = lambda name: os.path.join(into or folder, name)  # noqa: E731
    steps = [
        ("learning_curve.png",
         lambda: plots.plot_learning_curve(target("learning_curve.png"), task_name, headline_metric, rows, alphas,
                                           method)),
        ("eval_metrics.png", lambda: plots.plot_eval_metrics(target("eval_metrics.png"), rows, alphas, method)),
    ]
    if plot_goal_samples is not None and os.path.isfile(source("goal_samples.npy")):
        def goal_samples() -> None:
            proposed = load_method_goals(source(METHOD_GOALS_FILE))
            plot_goal_samples(target("goal_samples.png"), np.load(source("goal_samples.npy")), alphas, method=method,
                              **({} if proposed is None else {"method_goals": proposed}))

        steps.append(("goal_samples.png", goal_samples))
    if os.path.isfile(source("reached_goals.npz")):
        steps.append(("reached_goals.png", lambda: plots.plot_reached_goals_file(
            source("reached_goals.npz"), target("reached_goals.png"), method=method)))
    if any("train/exploration_final_episode_pickup" in row for row in rows):
        steps.append(("exploration_pickups.png",
                      lambda: plots.plot_exploration_pickups(target("exploration_pickups.png"), rows, alphas,
                                                             iterations_per_chunk, method)))
    return steps


def goal_samples_plotter(task_name: str, samples_shape: tuple[int, ...]) -> Callable:
    """The goal-samples figure of a task from what goal_samples.npy holds, without building
    the task: images [A, S, n, H, W, 3] (the image tasks), the point mass's positions
    [A, S, n, 2], or an image task's states on --observation state [A, S, n, D]."""
    import functools

    if len(samples_shape) == 6:
        return plots.plot_image_goal_samples
    if task_name == "pointmass":
        return plots.plot_pointmass_goal_samples
    if task_name not in plots.STATE_PLOT_AXES:
        raise ValueError(f"goal samples {samples_shape} of task {task_name!r}: no state figure for it (tasks with "
                         f"one: {', '.join(plots.STATE_PLOT_AXES)}, pointmass)")
    return functools.partial(plots.plot_state_goal_samples, axis_pairs=plots.STATE_PLOT_AXES[task_name],
                             names=plots.STATE_NAMES[task_name])


def redraw_run_folder(folder: str, into: str | None = None, say: Callable[[str], None] = print) -> list[str]:
    """Draw a run folder's figures again from its files (`python -m experiments.plot_results
    RUN_DIR`): metrics.jsonl, args.json, summary.json if written, goal_samples.npy (with
    goal_samples_method.npz where the run wrote one) and reached_goals.npz. Returns the failures as `write_each` does (each also said)."""
    import json

    from experiments.runner.run_folder import read_rows

    with open(os.path.join(folder, "args.json")) as f:
        args = json.load(f)
    rows = read_rows(os.path.join(folder, "metrics.jsonl"), report=say)
    if not rows:
        raise ValueError(f"{folder}/metrics.jsonl holds no row")
    iterations = args.get("iterations_per_eval") or 1
    if os.path.isfile(os.path.join(folder, "summary.json")):
        with open(os.path.join(folder, "summary.json")) as f:
            iterations = json.load(f)["learner_config"]["iterations_per_evaluation"]
    headline = {task: metric for metric, task in plots.HEADLINES.items()}.get(args.get("task"))
    task_name = args.get("task")
    if headline is None:  # a task the figures do not know by name: its headline from the rows
        task_name, headline = plots.task_of(rows)
    plotter = None
    if os.path.isfile(os.path.join(folder, "goal_samples.npy")):
        plotter = goal_samples_plotter(task_name, np.load(os.path.join(folder, "goal_samples.npy"), mmap_mode="r").shape)
    alphas = [float(alpha) for alpha in args["alpha"]]
    steps = figure_outputs(folder, task_name, headline, rows, alphas, args.get("method") or "skewfit", iterations,
                           plotter, into)
    failures = write_each(steps, say)
    for name, _ in steps:
        if not any(failure.startswith(name) for failure in failures):
            say(f"wrote {os.path.join(into or folder, name)}")
    return failures


def final_goal_set_evaluation(trainer, snapshots, goals, headline_metric: str, alphas) -> dict:
    """Every goal of `goals` (leaves [n, ...], the same for every run) once per run, from
    fresh envs reset from keys of FINAL_GOAL_SET_KEY (`learner.play_fresh_episodes`), with
    the deterministic policy of `snapshots` ([A, S]). Returns summary.json's "final_goal_set":
    episodes, the headline per alpha (mean, std over seeds, per seed) and every metric's
    per-run mean."""
    from skewfit_jax import learner, runtime

    count = int(goals.image.shape[0])
    played = learner.play_fresh_episodes(trainer, snapshots, goals, runtime.raw_key(FINAL_GOAL_SET_KEY))
    per_episode = {name: values for name, values in played.items() if name not in ("frames", "goal_observations")}
    return final_goal_set_summary(per_episode, count, headline_metric, alphas)


def final_goal_set_summary(per_episode: dict, count: int, headline_metric: str, alphas) -> dict:
    """summary.json's "final_goal_set" from per-episode metrics {name: [A, S, n]}."""
    means = {name: np.asarray(values, np.float64).mean(axis=-1) for name, values in per_episode.items()}
    headline = {f"{alpha:g}": {"mean": float(means[headline_metric][a].mean()),
                               "std": float(means[headline_metric][a].std()),
                               "per_seed": means[headline_metric][a].tolist()} for a, alpha in enumerate(alphas)}
    return {"episodes_per_run": count, "goal_set_key": FINAL_GOAL_SET_KEY, "headline": headline,
            "metrics": {name: {f"{alpha:g}": values[a].tolist() for a, alpha in enumerate(alphas)}
                        for name, values in means.items()}}


def format_headline(headline: dict) -> str:
    """{alpha: {"mean", "std"}} -> 'α=-0.5 0.0123±0.0045, α=0 ...'."""
    return ", ".join(f"α={alpha} {value['mean']:.4f}±{value['std']:.4f}" for alpha, value in headline.items())
