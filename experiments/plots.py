"""The figures every RL experiment writes into its run folder (matplotlib, Agg backend).

    learning_curve.png       the headline metric vs env steps, mean ± std over seeds, a line per alpha
    eval_metrics.png         every evaluation metric, same layout
    goal_samples.png         goals sampled from each alpha's final p_phi (paper Figs. 11-13)
    exploration_pickups.png  cumulative pickups during exploration (Pickup; paper Fig. 5)
"""

from __future__ import annotations

import math
import os

import numpy as np


def alpha_label(alpha: float) -> str:
    return "RIG / MLE (α=0)" if alpha == 0.0 else f"Skew-Fit (α={alpha:g})"


def plot_curves(out: str, task_name: str, headline_metric: str, rows: list[dict], alphas) -> None:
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
            ax.plot(steps, mean, label=alpha_label(alpha))
            ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
        ax.set_xlabel("env steps")
        ax.set_ylabel(name)

    fig, ax = plt.subplots(figsize=(5.5, 4))
    draw(ax, headline_metric)
    ax.set_title(f"{task_name}: {headline_metric}\n(mean ± std over seeds)", fontsize=10)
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
        ax.plot(steps, mean, label=alpha_label(alpha))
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
