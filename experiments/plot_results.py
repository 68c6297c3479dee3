"""Redraw the results figures from run folders, with the release's reference values.

    python -m experiments.plot_results docs/results [--smooth-epochs 25] [--out DIR]
    python -m experiments.plot_results RUN_DIR [--out DIR]     # a run folder's own figures again

Every sub-folder of the given directory that holds a `metrics.jsonl` (a run of
`experiments.door`, `.pusher`, `.pickup`, or one copied there with `compact_run`) becomes
`<out>/<folder>.png`: the task's headline metric against env steps, mean ± std over seeds,
a line per alpha, and the release's reference values (docs/settings.md, 'Reference results':
read off the authors' plots, placed on the env-step axis with the release's 10,000-step
pre-collection). The paper
smooths its curves over 25 epochs within each seed: `--smooth-epochs 25` does the same (a
trailing mean over the evaluations of the last 25 epochs) and says so in the title.

The task is read from the metric names, so partial runs without a summary.json draw too;
a `run.json` beside the metrics (card, date, commit, command, protocol, observation) goes into the title.
A run folder with goal_samples.npz / reached_goals.npz (`compact_run` keeps them) also
gets `<folder>_goal_samples.png` and `<folder>_reached_goals.png` (Figs. 11-13: the goals
each method proposes at the end, p_phi's samples and, where goal_samples_method.npz holds
them, the goal GAN's or DISCERN's own goals; and goals over the frames the final evaluation reached);
one with heatmap.npz (the newest `experiments.evaluate --goals grid` of the run) gets
`<folder>_heatmap.png` (Fig. 9b).

Comparison methods (`--method`, read from the folder's args.json): a run is labelled by its
method's title, and where the folders of one task and protocol hold more than one method,
`<task>_<protocol>_methods.png` draws every method's curve on one panel (Fig. 2). On Pickup,
`pickup_<protocol>_exploration_pickups.png` draws each method's cumulative pickups during
exploration (Fig. 5): the sum over iterations of the episodes whose cube was lifted at some
step, from the rows' `train/exploration_final_episode_pickup` (the fraction of an
iteration's episodes) and the env steps between rows.
Skew-Fit runs of one task on images in more than one folder (protocols, settings) are also
drawn side by side, a panel each on one y scale: `<task>_side_by_side.png`.
Given a run folder itself (metrics.jsonl and args.json: what `experiments.door` etc. write),
it draws that run's figures again, as the run's end does (`experiments.runner.final_outputs`):
learning_curve.png, eval_metrics.png, goal_samples.png, reached_goals.png and, on Pickup,
exploration_pickups.png, into the folder or --out; a figure that fails is named and the
others are drawn, exit status 3.
A sub-folder written by `experiments.offline_vae` (offline_vae.json and prior_samples.npz:
Fig. 8) is drawn again by that module's `redraw`.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil

import numpy as np

from experiments.runner import final_outputs
from experiments.runner.plots import HEADLINES, task_of  # noqa: F401 (plot_results.HEADLINES re-exported)

UNITS = {"door": "rad", "pusher": "m", "pickup": "m", "pointmass": "arena units"}
BASELINE_NAMES = {"pointmass": "MLE"}  # alpha = 0: the paper calls it RIG on the image tasks, MLE on the point mass
RELEASE_PRE_COLLECTION = 10_000
PICKUP_EPISODE_LENGTH = 50  # the Pickup preset's, for folders without a summary.json


def release_epoch_end(epoch: int) -> int:
    """Env steps at the end of release epoch e (0-based): the pre-collection, then 500 per epoch."""
    return RELEASE_PRE_COLLECTION + 500 * (epoch + 1)


# (env steps, value) read off the release's plots (docs/settings.md, 'Reference results'), and a plateau band
# (start, low, high).
REFERENCES = {
    "door": {"points": [(20_500, 0.2), (25_500, 0.1), (30_000, 0.05)], "band": (30_000, 0.04, 0.05)},
    "pusher": {"points": [(0, 0.10), (release_epoch_end(50), 0.063), (release_epoch_end(100), 0.055),
                          (release_epoch_end(300), 0.047), (release_epoch_end(900), 0.04)], "band": None},
    "pickup": {"points": [(0, 0.04), (release_epoch_end(480), 0.01)], "band": None},
}


def read_rows(path: str, evaluated_only: bool = True) -> list[dict]:
    """The rows of a metrics.jsonl: those with an evaluation (default), or every row (the
    exploration's metrics are in the others too)."""
    rows = []
    with open(path) as f:
        for line in f:
            if line.strip():
                rows.append(json.loads(line))
    return [row for row in rows if row.get("evaluated", True) or not evaluated_only]


def curves(rows: list[dict], metric: str, smooth_epochs: int = 0) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """{alpha: (env steps [T], values [S, T])}, optionally smoothed over the last `smooth_epochs`
    epochs' evaluations within each seed (500 env steps per epoch)."""
    result = {}
    for alpha in sorted({row["alpha"] for row in rows}, reverse=True):
        mine = [row for row in rows if row["alpha"] == alpha and row.get(metric) is not None]
        steps = np.array(sorted({row["env_steps"] for row in mine}))
        seeds = sorted({row["seed"] for row in mine})
        table = {(row["seed"], row["env_steps"]): row[metric] for row in mine}
        values = np.array([[table.get((seed, step), np.nan) for step in steps] for seed in seeds], np.float64)
        if smooth_epochs > 0:
            window = smooth_epochs * 500
            smoothed = np.empty_like(values)
            for t, step in enumerate(steps):
                inside = (steps > step - window) & (steps <= step)
                smoothed[:, t] = np.nanmean(values[:, inside], axis=1)
            values = smoothed
        result[alpha] = (steps, values)
    return result


METHOD_TITLES = {"skewfit": None, "rig": "RIG", "her": "RIG + HER", "count": "RIG + #Exploration",
                 "icm": "RIG + ICM", "discern-g": "RIG + DISCERN-g", "discern": "RIG + DISCERN",
                 "autogoal-gan": "RIG + AutoGoal GAN"}  # experiments/runner/methods.py's titles


def run_info(folder: str) -> dict:
    """run.json and args.json of a run folder merged (run.json wins); {} when neither exists."""
    info = {}
    for name in ("args.json", "run.json"):
        if os.path.isfile(os.path.join(folder, name)):
            with open(os.path.join(folder, name)) as f:
                info.update(json.load(f))
    return info


def curve_label(task: str, method: str, alpha: float, num_seeds: int) -> str:
    title = METHOD_TITLES.get(method)
    if title is None:  # skewfit: Skew-Fit at α < 0, RIG (MLE on the point mass) at α = 0
        title = f"{BASELINE_NAMES.get(task, 'RIG')} (α=0)" if alpha == 0.0 else f"Skew-Fit (α={alpha:g})"
    return f"{title}, {num_seeds} seeds"


def draw_curves(ax, task: str, method: str, series: dict, band_alpha: float = 0.25) -> None:
    """{alpha: (steps [T], values [S, T])} as mean ± std over seeds, in the method's colour
    (`experiments.runner.plots.series_colour`: the same in every figure)."""
    from experiments.runner.plots import series_colour

    for alpha, (steps, values) in series.items():
        mean, std = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
        colour = series_colour(method, alpha)
        ax.plot(steps, mean, label=curve_label(task, method, alpha, values.shape[0]), color=colour)
        ax.fill_between(steps, mean - std, mean + std, alpha=band_alpha, color=colour)


def draw_reference(ax, task: str) -> None:
    """The release's values read off its plots (docs/settings.md, 'Reference results'), and its plateau band."""
    reference = REFERENCES.get(task)
    if reference:
        xs, ys = zip(*reference["points"])
        ax.plot(xs, ys, "k*", ms=8, label="release (Skew-Fit, read off its plots)")
        if reference["band"]:
            start, low, high = reference["band"]
            ax.fill_between([start, ax.get_xlim()[1]], low, high, color="k", alpha=0.08, label="release plateau")


def plot_side_by_side(task: str, folders: list[str], out_path: str, smooth_epochs: int = 0) -> dict:
    """One panel per run folder of one task (Skew-Fit against RIG under each protocol or
    setting), on one y scale: `<task>_side_by_side.png`. A panel is titled by its run.json's
    "label" (else its protocol) and its card, date and commit; the release's values drawn in."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(folders), figsize=(4.6 * len(folders), 4.0), sharey=True, squeeze=False)
    metric = None
    for ax, folder in zip(axes[0], folders):
        info = run_info(folder)
        rows = read_rows(os.path.join(folder, "metrics.jsonl"))
        metric = task_of(rows)[1]
        draw_curves(ax, task, info.get("method", "skewfit"), curves(rows, metric, smooth_epochs))
        draw_reference(ax, task)
        label = info.get("label") or f"--protocol {info.get('protocol', 'paper')}"
        where = ", ".join(str(info[k]) for k in ("card", "date", "commit") if info.get(k))
        ax.set_title(f"{label}\n{where}", fontsize=8)
        ax.set_xlabel("env steps")
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel(f"{metric} ({UNITS[task]})")
    title = f"{task}: {metric}, Skew-Fit against RIG under each protocol"
    fig.suptitle(title + (f", smoothed over {smooth_epochs} epochs" if smooth_epochs else ""), fontsize=10)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
    return {"task": task, "metric": metric, "figure": out_path}


def plot_run(folder: str, out_path: str, smooth_epochs: int = 0) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_rows(os.path.join(folder, "metrics.jsonl"))
    task, metric = task_of(rows)
    info = run_info(folder)
    fig, ax = plt.subplots(figsize=(6.2, 4.2))
    draw_curves(ax, task, info.get("method", "skewfit"), curves(rows, metric, smooth_epochs))
    draw_reference(ax, task)
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"{metric} ({UNITS[task]})")
    title = f"{task}: {metric}" + (f" — {info['protocol']} protocol" if info.get("protocol") else "")
    if info.get("observation", "image") != "image":  # --observation state: no images
        title += f", {info['observation']} observations"
    if smooth_epochs:
        title += f", smoothed over {smooth_epochs} epochs"
    subtitle = ", ".join(str(info[k]) for k in ("card", "date", "commit") if info.get(k))
    ax.set_title(title + (f"\n{subtitle}" if subtitle else "") + ("  (partial run)" if info.get("partial") else ""),
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_path, dpi=120)
    plt.close(fig)
    return {"task": task, "metric": metric, "figure": out_path}


def cumulative_pickups(rows: list[dict], episode_length: int) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """{alpha: (env steps [T], cumulative exploration pickups [S, T])}: per seed, the sum over
    rows of (pickup fraction of the row's episodes) × (episodes since the previous row =
    env steps since it / episode_length). Rows without the metric add nothing."""
    result = {}
    for alpha in sorted({row["alpha"] for row in rows}, reverse=True):
        mine = [row for row in rows if row["alpha"] == alpha]
        steps = np.array(sorted({row["env_steps"] for row in mine}))
        seeds = sorted({row["seed"] for row in mine})
        table = {(row["seed"], row["env_steps"]): row.get("train/exploration_final_episode_pickup") for row in mine}
        totals = np.zeros((len(seeds), len(steps)))
        for i, seed in enumerate(seeds):
            previous, total = 0, 0.0
            for t, step in enumerate(steps):
                fraction = table.get((seed, step))
                if fraction is not None:
                    total += float(fraction) * (step - previous) / episode_length
                previous = step
                totals[i, t] = total
        result[alpha] = (steps, totals)
    return result


def plot_methods(task: str, protocol: str, folders: list[str], out_path: str, smooth_epochs: int = 0,
                 pickups: bool = False) -> dict:
    """Every method's curve of one task and protocol on one panel: the headline metric (Fig. 2),
    or with `pickups` the cumulative exploration pickups (Fig. 5)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.8, 4.4))
    metric = None
    for folder in folders:
        info = run_info(folder)
        if pickups:
            episode_length = PICKUP_EPISODE_LENGTH
            if os.path.isfile(os.path.join(folder, "summary.json")):
                with open(os.path.join(folder, "summary.json")) as f:
                    episode_length = int(json.load(f)["learner_config"]["episode_length"])
            series = cumulative_pickups(read_rows(os.path.join(folder, "metrics.jsonl"), evaluated_only=False),
                                        episode_length)
        else:
            rows = read_rows(os.path.join(folder, "metrics.jsonl"))
            metric = task_of(rows)[1]
            series = curves(rows, metric, smooth_epochs)
        draw_curves(ax, task, info.get("method", "skewfit"), series, band_alpha=0.2)
    ax.set_xlabel("env steps")
    if pickups:
        ax.set_ylabel("cumulative pickups during exploration")
        title = f"{task}: exploration pickups (Fig. 5), {protocol} protocol"
    else:
        ax.set_ylabel(f"{metric} ({UNITS[task]})")
        title = f"{task}: {metric} by method (Fig. 2), {protocol} protocol"
        if smooth_epochs:
            title += f", smoothed over {smooth_epochs} epochs"
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_path, dpi=120)
    plt.close(fig)
    return {"task": task, "metric": "exploration_pickups" if pickups else metric, "figure": out_path}


def plot_comparisons(runs: list[tuple[str, str]], out: str, smooth_epochs: int = 0) -> list[dict]:
    """runs: (folder, task) of the drawn run folders. The Fig. 2 panel of each (task, protocol)
    with more than one method, and Fig. 5 of each Pickup protocol with any run."""
    groups: dict[tuple[str, str], list[str]] = {}
    for folder, task in runs:
        info = run_info(folder)
        groups.setdefault((task, str(info.get("protocol", "paper"))), []).append(folder)
    drawn = []
    suffix = f"_smoothed{smooth_epochs}" if smooth_epochs else ""
    skewfit_images: dict[str, list[str]] = {}  # Skew-Fit against RIG on images, per task
    for folder, task in runs:
        info = run_info(folder)
        if info.get("method", "skewfit") == "skewfit" and info.get("observation", "image") == "image":
            skewfit_images.setdefault(task, []).append(folder)
    for task, folders in sorted(skewfit_images.items()):
        if len(folders) > 1:
            drawn.append(plot_side_by_side(task, sorted(folders),
                                           os.path.join(out, f"{task}_side_by_side{suffix}.png"), smooth_epochs))
    for (task, protocol), folders in sorted(groups.items()):
        methods = {run_info(folder).get("method", "skewfit") for folder in folders}
        if len(methods) > 1:
            drawn.append(plot_methods(task, protocol, folders,
                                      os.path.join(out, f"{task}_{protocol}_methods{suffix}.png"), smooth_epochs))
        if task == "pickup":
            drawn.append(plot_methods(task, protocol, folders,
                                      os.path.join(out, f"pickup_{protocol}_exploration_pickups.png"), pickups=True))
    return drawn


def plot_goal_images(folder: str, out: str, name: str) -> list[str]:
    """The image figures of a run folder that holds them: `<name>_goal_samples.png` from
    goal_samples.npz (the goals each method proposes at the end; Figs. 11-13),
    `<name>_reached_goals.png` from reached_goals.npz (goal over the last frame; Figs.
    11-13) and `<name>_heatmap.png` from heatmap.npz (`experiments.evaluate --goals grid`;
    Fig. 9b)."""
    from experiments.runner import plots

    figures = []
    method = run_info(folder).get("method") or "skewfit"
    if os.path.isfile(os.path.join(folder, "goal_samples.npz")):
        proposed = final_outputs.load_method_goals(os.path.join(folder, final_outputs.METHOD_GOALS_FILE))
        with np.load(os.path.join(folder, "goal_samples.npz")) as data:
            figures.append(os.path.join(out, f"{name}_goal_samples.png"))
            plots.plot_image_goal_samples(figures[-1], data["samples"], data["alphas"].tolist(), method=method,
                                          method_goals=proposed)
    if os.path.isfile(os.path.join(folder, "reached_goals.npz")):
        figures.append(plots.plot_reached_goals_file(os.path.join(folder, "reached_goals.npz"),
                                                     os.path.join(out, f"{name}_reached_goals.png"), method=method))
    if os.path.isfile(os.path.join(folder, "heatmap.npz")):
        figures.append(plots.plot_goal_heatmap_file(os.path.join(folder, "heatmap.npz"),
                                                    os.path.join(out, f"{name}_heatmap.png"), method=method))
    return figures


def compact_run(run_dir: str, dest: str, info: dict) -> None:
    """Copy a run folder's metrics into `dest` without the per-chunk training diagnostics
    (evaluation and exploration metrics stay), plus summary.json if present and `info` as
    run.json: what `docs/results/` keeps so every figure can be redrawn."""
    os.makedirs(dest, exist_ok=True)
    with open(os.path.join(run_dir, "metrics.jsonl")) as f, open(os.path.join(dest, "metrics.jsonl"), "w") as g:
        for line in f:
            if line.strip():
                row = json.loads(line)
                row = {k: v for k, v in row.items() if not k.startswith("train/") or k.startswith("train/exploration")}
                g.write(json.dumps(row) + "\n")
    for name in ("summary.json", "args.json"):
        if os.path.isfile(os.path.join(run_dir, name)):
            with open(os.path.join(run_dir, name)) as f, open(os.path.join(dest, name), "w") as g:
                g.write(f.read())
    heatmaps = sorted(glob.glob(os.path.join(run_dir, "evaluations", "*_grid_*", "heatmap.npz")))
    if heatmaps:  # the newest grid evaluation (Fig. 9b)
        shutil.copyfile(heatmaps[-1], os.path.join(dest, "heatmap.npz"))
    if os.path.isfile(os.path.join(run_dir, "reached_goals.npz")):
        shutil.copyfile(os.path.join(run_dir, "reached_goals.npz"), os.path.join(dest, "reached_goals.npz"))
    if os.path.isfile(os.path.join(run_dir, "goal_samples.npy")) and os.path.isfile(os.path.join(run_dir, "summary.json")):
        samples = np.load(os.path.join(run_dir, "goal_samples.npy"))
        if samples.ndim == 6 and samples.dtype == np.uint8:  # decoded image goals [A, S, n, H, W, 3]
            with open(os.path.join(run_dir, "summary.json")) as f:
                alphas = json.load(f)["alphas"]
            np.savez_compressed(os.path.join(dest, "goal_samples.npz"), samples=samples,
                                alphas=np.asarray(alphas, np.float32))
            if os.path.isfile(os.path.join(run_dir, final_outputs.METHOD_GOALS_FILE)):  # the method's own goals
                shutil.copyfile(os.path.join(run_dir, final_outputs.METHOD_GOALS_FILE),
                                os.path.join(dest, final_outputs.METHOD_GOALS_FILE))
    with open(os.path.join(dest, "run.json"), "w") as f:
        json.dump(info, f, indent=2)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m experiments.plot_results", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("results", help="a directory of run folders (e.g. docs/results), or one run folder")
    parser.add_argument("--out", default=None, help="where the figures go (default: the results directory)")
    parser.add_argument("--smooth-epochs", type=int, default=0, help="trailing mean over this many epochs (paper: 25)")
    args = parser.parse_args(argv)
    if not os.path.isdir(args.results):
        parser.error(f"results={args.results!r} is not a directory")
    if all(os.path.isfile(os.path.join(args.results, name)) for name in ("metrics.jsonl", "args.json")):
        if args.out:  # a run folder itself: its own figures again
            os.makedirs(args.out, exist_ok=True)
        failures = final_outputs.redraw_run_folder(args.results, args.out,
                                                   say=lambda line: print(f"[plot_results] {line}", flush=True))
        if failures:
            raise SystemExit(final_outputs.EXIT_OUTPUTS_MISSING)
        return [{"figure": os.path.join(args.out or args.results, name)} for name in ("learning_curve.png",)]
    if args.smooth_epochs < 0:
        parser.error(f"--smooth-epochs={args.smooth_epochs} must be >= 0")
    out = args.out or args.results
    os.makedirs(out, exist_ok=True)
    drawn, runs = [], []
    for name in sorted(os.listdir(args.results)):
        folder = os.path.join(args.results, name)
        if os.path.isfile(os.path.join(folder, "metrics.jsonl")):
            suffix = f"_smoothed{args.smooth_epochs}" if args.smooth_epochs else ""
            drawn.append(plot_run(folder, os.path.join(out, f"{name}{suffix}.png"), args.smooth_epochs))
            print(f"[plot_results] {name}: {drawn[-1]['task']} -> {drawn[-1]['figure']}", flush=True)
            task = drawn[-1]["task"]
            runs.append((folder, task))
            for figure in plot_goal_images(folder, out, name):
                print(f"[plot_results] {name}: {figure}", flush=True)
                drawn.append({"task": task, "metric": "goal_images", "figure": figure})
        elif os.path.isfile(os.path.join(folder, "offline_vae.json")):  # a run of experiments.offline_vae (Fig. 8)
            from experiments import offline_vae

            drawn.append({"task": "door_offline_vae", "metric": "open_fraction",
                          "figure": offline_vae.redraw(folder, os.path.join(out, f"{name}.png"))})
            print(f"[plot_results] {name}: offline VAE (Fig. 8) -> {drawn[-1]['figure']}", flush=True)
    for figure in plot_comparisons(runs, out, args.smooth_epochs):
        print(f"[plot_results] {figure['task']}: {figure['figure']}", flush=True)
        drawn.append(figure)
    if not drawn:
        parser.error(f"no run folder with a metrics.jsonl or an offline_vae.json in {args.results}")
    return drawn


if __name__ == "__main__":
    main()
