"""The figures every RL experiment writes into its run folder (matplotlib, Agg backend).

    learning_curve.png       the headline metric vs env steps, mean ± std over seeds, a line per alpha
    eval_metrics.png         every evaluation metric, same layout
    goal_samples.png         goals sampled from each alpha's final p_phi (paper Figs. 11-13) and, for a
                             method that proposes its own goals (the goal GAN's set, DISCERN's goal
                             buffer: goal_samples_method.npz), those goals in a row beside them
    reached_goals.png (+ .npz)  the final evaluation's goals over the frames its episodes ended
                             in (paper Figs. 11-13)
    heatmap.png (+ .npz)     a metric per goal location (`experiments.evaluate --goals grid`; Fig. 9b)
    exploration_pickups.png  cumulative pickups during exploration (Pickup; paper Fig. 5)
"""

from __future__ import annotations

import math
import warnings

import numpy as np

# One colour per method in every figure (the run's own and `experiments.plot_results`):
# Skew-Fit blue (darker for a stronger skew), RIG orange, each comparison method its own.
METHOD_COLOURS = {"rig": "tab:orange", "her": "tab:green", "count": "tab:red", "icm": "tab:purple",
                  "discern-g": "tab:brown", "discern": "tab:pink", "autogoal-gan": "tab:olive"}


# Each task's headline metric (learning_curve.png, `experiments.plot_results`), and the task a
# run's rows belong to read from it (for run folders without a summary.json).
HEADLINES = {"final_angle_difference": "door", "final_puck_distance": "pusher",
             "final_object_distance": "pickup", "final_distance": "pointmass"}


def task_of(rows: list[dict]) -> tuple[str, str]:
    for metric, task in HEADLINES.items():
        if any(metric in row for row in rows):
            return task, metric
    raise ValueError("no headline metric (final_angle_difference, final_puck_distance, final_object_distance, "
                     "final_distance) in these rows")


# --observation state: what each coordinate of a task's sim_state is, and the planes the
# goal-sample figure draws (Pickup's x coordinates are fixed at 0).
STATE_NAMES = {
    "door": ("hand x (m)", "hand y (m)", "hand z (m)", "door angle (rad)"),
    "pusher": ("hand x (m)", "hand y (m)", "puck x (m)", "puck y (m)"),
    "pickup": ("hand x (m)", "hand y (m)", "hand z (m)", "cube x (m)", "cube y (m)", "cube z (m)"),
}
STATE_PLOT_AXES = {"door": ((0, 1), (2, 3)), "pusher": ((0, 1), (2, 3)), "pickup": ((1, 2), (4, 5))}


def series_colour(method: str, alpha: float):
    """The colour of one curve: `method` as `--method` spells it (skewfit trains Skew-Fit at
    alpha < 0 and RIG at alpha = 0), alpha in [-1, 0]."""
    if method == "skewfit" and alpha != 0.0:
        import matplotlib

        return matplotlib.colormaps["Blues"](0.55 + 0.4 * min(1.0, abs(float(alpha))))
    if method == "skewfit":
        return METHOD_COLOURS["rig"]
    if method not in METHOD_COLOURS:
        raise ValueError(f"method={method!r} has no colour; known: skewfit, {', '.join(METHOD_COLOURS)}")
    return METHOD_COLOURS[method]


def method_title(method: str) -> str:
    """The paper's name of a --method (`experiments.runner.methods`), e.g. "RIG + HER"."""
    from experiments.runner import methods

    if method not in methods.DEFINITIONS:
        raise ValueError(f"method={method!r} is not one of {', '.join(methods.METHODS)}")
    return methods.DEFINITIONS[method].title


def alpha_label(alpha: float, method: str = "skewfit") -> str:
    """A run's name in a figure: --method skewfit's runs are Skew-Fit (α < 0) and RIG / MLE
    (α = 0); any other method's runs its title ("RIG + HER"), with α where it is not 0."""
    if method != "skewfit":
        return method_title(method) if alpha == 0.0 else f"{method_title(method)} (α={alpha:g})"
    return "RIG / MLE (α=0)" if alpha == 0.0 else f"Skew-Fit (α={alpha:g})"


def goal_row_label(alpha: float, method: str = "skewfit") -> str:
    """The goal-samples figures' name of an alpha's row: α=… for --method skewfit (whose rows
    differ by α alone), the method's title otherwise."""
    return f"α={alpha:g}" if method == "skewfit" else alpha_label(alpha, method)


def method_goals_title(method: str) -> str:
    return f"{method_title(method)}: proposed goals"


def _method_goal_rows(method_goals, alphas) -> tuple[np.ndarray, np.ndarray] | None:
    """(goals [A, S, k, ...], valid [A, S, k] bool) of a `method_goals` {"goals", "valid"}
    (goal_samples_method.npz), checked against the alphas; None for None."""
    if method_goals is None:
        return None
    goals, valid = np.asarray(method_goals["goals"]), np.asarray(method_goals["valid"], bool)
    if goals.shape[:3] != valid.shape or goals.shape[0] != len(alphas):
        raise ValueError(f"method goals {goals.shape} with valid {valid.shape} must be [A, S, k, ...] and [A, S, k] "
                         f"with A = {len(alphas)} alphas")
    return goals, valid


def evaluation_metric_names(rows: list[dict]) -> list[str]:
    """The evaluation metrics (final_*, buffer_*) that any row holds, sorted: pre-collection
    rows hold none, and a metric may be missing from some rows."""
    return sorted({k for row in rows for k in row if k.startswith("final_") or k.startswith("buffer_")})


def _draw_metric(ax, rows: list[dict], name: str, alphas, method: str) -> None:
    """mean ± std over seeds of `name` against env steps, a line per alpha (rows without it skipped)."""
    for alpha in alphas:
        mine = [r for r in rows if r["alpha"] == alpha and r.get(name) is not None]
        steps = sorted({r["env_steps"] for r in mine})
        if not steps:
            continue
        by_step = [np.array([r[name] for r in mine if r["env_steps"] == s], np.float64) for s in steps]
        mean = np.array([values.mean() for values in by_step])
        std = np.array([values.std() for values in by_step])
        colour = series_colour(method, alpha)
        ax.plot(steps, mean, label=alpha_label(alpha, method), color=colour)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25, color=colour)
    ax.set_xlabel("env steps")
    ax.set_ylabel(name)


def plot_learning_curve(path: str, task_name: str, headline_metric: str, rows: list[dict], alphas,
                        method: str = "skewfit") -> str:
    """The headline metric against env steps (mean ± std over seeds, a line per alpha)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not any(row.get(headline_metric) is not None for row in rows):
        raise ValueError(f"no row holds {headline_metric} (no evaluation was recorded)")
    fig, ax = plt.subplots(figsize=(5.5, 4))
    _draw_metric(ax, rows, headline_metric, alphas, method)
    ax.set_title(f"{task_name}: {headline_metric}\n(mean ± std over seeds)", fontsize=10)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_eval_metrics(path: str, rows: list[dict], alphas, method: str = "skewfit") -> str:
    """Every evaluation metric any row holds, a panel each (same layout as the learning curve)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = evaluation_metric_names(rows)
    if not names:
        raise ValueError("no row holds an evaluation metric (final_* or buffer_*)")
    cols = min(3, len(names))
    rows_n = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.5 * cols, 3.4 * rows_n), squeeze=False)
    for ax, name in zip(axes.flat, names):
        _draw_metric(ax, rows, name, alphas, method)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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


def plot_exploration_pickups(path: str, rows: list[dict], alphas, iterations_per_chunk: int,
                             method: str = "skewfit") -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for alpha in alphas:
        steps, pickups = cumulative_exploration_pickups(rows, alpha, iterations_per_chunk)
        if not steps.size:
            continue
        mean, std = pickups.mean(0), pickups.std(0)
        colour = series_colour(method, alpha)
        ax.plot(steps, mean, label=alpha_label(alpha, method), color=colour)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25, color=colour)
    ax.set_xlabel("env steps")
    ax.set_ylabel("cumulative pickups during exploration")
    ax.set_title("exploration episodes with the object lifted (paper Fig. 5)\n(mean ± std over seeds)", fontsize=10)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_image_goal_samples(path: str, samples: np.ndarray, alphas, method: str = "skewfit",
                            method_goals: dict | None = None) -> None:
    """samples [A, S, n, 48, 48, 3] uint8 -> one row of seed-0 samples per alpha; with
    method_goals ({"goals": [A, S, k, 48, 48, 3] uint8, "valid": [A, S, k]}: the goals the
    method proposed, goal_samples_method.npz) a second row per alpha of seed 0's valid ones."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    proposed = _method_goal_rows(method_goals, alphas)
    per_alpha = 1 if proposed is None else 2
    num = samples.shape[2] if proposed is None else max(samples.shape[2], proposed[0].shape[2])
    fig, axes = plt.subplots(per_alpha * len(alphas), num, figsize=(0.9 * num, 1.0 * per_alpha * len(alphas) + 0.3),
                             squeeze=False)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    for a, alpha in enumerate(alphas):
        rows = [(samples[a, 0], np.ones(samples.shape[2], bool), "p_phi samples")]
        if proposed is not None:
            rows.append((proposed[0][a, 0], proposed[1][a, 0], method_goals_title(method).replace(": ", ":\n")))
        for r, (images, valid, what) in enumerate(rows):
            row = axes[per_alpha * a + r]
            for j in range(num):
                if j < len(images) and valid[j]:
                    row[j].imshow(images[j])
                elif j > 0 or np.any(valid):
                    row[j].axis("off")
            if not np.any(valid):
                row[0].text(0.5, 0.5, "none yet", ha="center", va="center", fontsize=7, transform=row[0].transAxes)
            label = goal_row_label(alpha, method) if proposed is None else (
                f"{goal_row_label(alpha, method)}\n{what}" if r == 0 else what)  # the method row: its title
            row[0].set_ylabel(label, fontsize=8 if proposed is None else 6)
    fig.suptitle("goals sampled from p_phi (decoded z ~ N(0, I))" + ("" if proposed is None else
                 f" and the goals {method_title(method)} proposed") + ", seed 0", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_state_goal_samples(path: str, samples: np.ndarray, alphas, axis_pairs, names, method: str = "skewfit",
                            method_goals: dict | None = None) -> None:
    """samples [A, S, n, D] float states -> per alpha, seed 0's samples in each plane of
    axis_pairs ((i, j) dimension pairs), the axes named by names [D]; with method_goals
    ({"goals": [A, S, k, D], "valid": [A, S, k]}) the method's valid goals in a second colour."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = np.asarray(samples)
    proposed = _method_goal_rows(method_goals, alphas)
    if samples.ndim != 4 or any(max(pair) >= samples.shape[-1] for pair in axis_pairs):
        raise ValueError(f"samples {samples.shape} must be [A, S, n, D] with every dimension of axis_pairs="
                         f"{axis_pairs} below D")
    rows, columns = len(alphas), len(axis_pairs)
    fig, axes = plt.subplots(rows, columns, figsize=(3.0 * columns, 2.8 * rows), squeeze=False)
    for a, alpha in enumerate(alphas):
        for c, (i, j) in enumerate(axis_pairs):
            ax = axes[a, c]
            ax.scatter(samples[a, 0, :, i], samples[a, 0, :, j], s=2, alpha=0.4, rasterized=True,
                       label="p_phi samples")
            if proposed is not None:
                mine = np.asarray(proposed[0][a, 0], np.float64)[proposed[1][a, 0]]
                ax.scatter(mine[:, i], mine[:, j], s=4, alpha=0.6, color="tab:red", rasterized=True,
                           label=method_goals_title(method))
                ax.legend(fontsize=6)
            ax.set_xlabel(names[i], fontsize=8)
            ax.set_ylabel(names[j], fontsize=8)
            ax.tick_params(labelsize=7)
            ax.set_title(goal_row_label(alpha, method), fontsize=8)
    fig.suptitle("goal states sampled from p_phi" + ("" if proposed is None else
                 f" and the goals {method_title(method)} proposed") + ", seed 0", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_pointmass_goal_samples(path: str, samples, alphas, method: str = "skewfit") -> None:
    """samples [A, S, n, 2]: scatter of seed 0's p_phi samples per alpha over the point-mass
    corridor (`experiments.pointmass`)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(alphas), figsize=(3.2 * len(alphas), 3.3), squeeze=False)
    for a, alpha in enumerate(alphas):
        ax = axes[0, a]
        ax.add_patch(plt.Rectangle((-0.5, -0.5), 1.0, 1.0, color="0.8"))
        ax.scatter(samples[a, 0, :, 0], samples[a, 0, :, 1], s=1, alpha=0.5, rasterized=True)
        ax.set_xlim(-1.3, 1.3)
        ax.set_ylim(-1.3, 1.3)
        ax.set_aspect("equal")
        ax.set_title(alpha_label(alpha, method), fontsize=9)
    fig.suptitle("goals sampled from the final p_phi (seed 0)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_reached_goals(path_npz: str, goals: np.ndarray, final_frames: np.ndarray, final_metric: np.ndarray,
                       metric_name: str, alphas, env_steps: int) -> None:
    """goals, final_frames [A, S, n, H, W, 3] uint8, final_metric [A, S, n] -> a compressed
    .npz that `plot_reached_goals_file` draws (and `experiments.plot_results` redraws)."""
    goals, final_frames, final_metric = np.asarray(goals), np.asarray(final_frames), np.asarray(final_metric)
    if goals.ndim != 6 or goals.dtype != np.uint8 or goals.shape != final_frames.shape:
        raise ValueError(f"goals {goals.shape} {goals.dtype} and final_frames {final_frames.shape} must be the same "
                         "[A, S, n, H, W, 3] uint8 images")
    if final_metric.shape != goals.shape[:3]:
        raise ValueError(f"final_metric {final_metric.shape} must be [A, S, n] = {goals.shape[:3]}")
    if len(alphas) != goals.shape[0]:
        raise ValueError(f"{len(alphas)} alphas for {goals.shape[0]} alpha rows")
    np.savez_compressed(path_npz, goals=goals, final_frames=final_frames, final_metric=final_metric.astype(np.float32),
                        alphas=np.asarray(alphas, np.float32), metric_name=np.asarray(metric_name),
                        env_steps=np.asarray(env_steps, np.int64))


def plot_reached_goals_file(path_npz: str, path_png: str, seed: int = 0, max_episodes: int = 8,
                            method: str = "skewfit") -> str:
    """Draw a `save_reached_goals` file: per alpha, the goals of seed `seed`'s first
    `max_episodes` final evaluation episodes (top row) over the frame each episode ended in
    (bottom row), titled with the episode's final metric; rows named by `alpha_label`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with np.load(path_npz) as data:
        goals, frames, metric = data["goals"], data["final_frames"], data["final_metric"]
        alphas, metric_name, env_steps = data["alphas"].tolist(), str(data["metric_name"]), int(data["env_steps"])
    if not 0 <= seed < goals.shape[1]:
        raise ValueError(f"seed={seed} is not in [0, {goals.shape[1]}) (the file holds {goals.shape[1]} seeds)")
    num = min(goals.shape[2], max_episodes)
    fig, axes = plt.subplots(2 * len(alphas), num, figsize=(1.0 * num + 0.4, 2.1 * len(alphas) + 0.5), squeeze=False)
    for a, alpha in enumerate(alphas):
        for j in range(num):
            for k, (image, what) in enumerate(((goals[a, seed, j], "goal"), (frames[a, seed, j], "reached"))):
                ax = axes[2 * a + k, j]
                ax.imshow(image)
                ax.set_xticks([])
                ax.set_yticks([])
                if j == 0:
                    ax.set_ylabel(f"{alpha_label(alpha, method)}\n{what}" if k == 0 else what, fontsize=7)
            axes[2 * a, j].set_title(f"{metric[a, seed, j]:.3f}", fontsize=7)
    fig.suptitle(f"final evaluation at {env_steps:,} env steps, seed {seed}: goal over the last frame\n"
                 f"(number: {metric_name} of the episode)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path_png, dpi=110)
    plt.close(fig)
    return path_png


def save_goal_heatmap(path_npz: str, final_metric: np.ndarray, cell_ids: np.ndarray, cells: int, metric_name: str,
                      alphas, env_steps: int) -> None:
    """final_metric [A, S, n] of the episodes towards the goal cells `cell_ids` [n] (row-major
    x, y ids on a cells x cells grid) -> a .npz with `grid` [A, S, cells, cells] (NaN in the
    cells without a goal), which `plot_goal_heatmap_file` draws."""
    final_metric, cell_ids = np.asarray(final_metric, np.float32), np.asarray(cell_ids)
    if final_metric.ndim != 3 or final_metric.shape[2] != cell_ids.shape[0] or cell_ids.ndim != 1:
        raise ValueError(f"final_metric {final_metric.shape} must be [A, S, n] with n = {cell_ids.shape} cell ids")
    if len(alphas) != final_metric.shape[0]:
        raise ValueError(f"{len(alphas)} alphas for {final_metric.shape[0]} alpha rows")
    if cell_ids.size and (cell_ids.min() < 0 or cell_ids.max() >= cells * cells or len(set(cell_ids.tolist())) != cell_ids.size):
        raise ValueError(f"cell_ids must be distinct ids in [0, {cells * cells})")
    grid = np.full(final_metric.shape[:2] + (cells * cells,), np.nan, np.float32)
    grid[:, :, cell_ids] = final_metric
    np.savez_compressed(path_npz, grid=grid.reshape(final_metric.shape[:2] + (cells, cells)),
                        alphas=np.asarray(alphas, np.float32), metric_name=np.asarray(metric_name),
                        env_steps=np.asarray(env_steps, np.int64))


def plot_goal_heatmap_file(path_npz: str, path_png: str, method: str = "skewfit") -> str:
    """Draw a `save_goal_heatmap` file: per alpha, the metric per goal location averaged over
    seeds (x to the right, y up, over [-1, 1]^2), one colour scale for every panel."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with np.load(path_npz) as data:
        grid, alphas = data["grid"], data["alphas"].tolist()
        metric_name, env_steps = str(data["metric_name"]), int(data["env_steps"])
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the block's cells are NaN in every seed
        per_alpha = np.nanmean(grid, axis=1)  # [A, cells, cells]: x index, y index
    top = float(np.nanmax(per_alpha))
    fig, axes = plt.subplots(1, len(alphas), figsize=(3.3 * len(alphas) + 0.8, 3.2), squeeze=False)
    for a, alpha in enumerate(alphas):
        ax = axes[0, a]
        image = ax.imshow(per_alpha[a].T, origin="lower", extent=(-1, 1, -1, 1), vmin=0.0, vmax=top, cmap="viridis")
        ax.set_title(f"{alpha_label(alpha, method)}\nmean {np.nanmean(per_alpha[a]):.3f} over goals, {grid.shape[1]} seeds",
                     fontsize=8)
        ax.plot([-1], [-1], "r*", ms=9, clip_on=False)  # the start
        ax.set_xticks([-1, 0, 1])
        ax.set_yticks([-1, 0, 1])
    fig.colorbar(image, ax=axes[0].tolist(), shrink=0.85, label=metric_name)
    fig.suptitle(f"{metric_name} per goal location at {env_steps:,} env steps (star: the start)", fontsize=9)
    fig.savefig(path_png, dpi=120)
    plt.close(fig)
    return path_png
