"""Videos of evaluation episodes: the goal image next to the frames the policy saw.

    paths = write_run_videos(folder, frames, goals, final_metric, metric_name, alphas)

frames [A, S, n, T, H, W, 3] uint8 (n episodes of T frames per run), goals [A, S, n, H, W, 3]
uint8, final_metric [A, S, n]. One file per run, `alpha=<a>_seed=<s>.mp4`: the n episodes
one after another, each frame the goal (left) and the observation (right), both enlarged
`scale` times without smoothing, under a title bar with the run, the episode and its final
metric. MP4 (H.264, through imageio-ffmpeg) when that package is installed, else GIF
(Pillow), and the choice is printed once.
"""

from __future__ import annotations

import importlib.util
import os
import warnings

import numpy as np
from PIL import Image, ImageDraw

TITLE_HEIGHT = 32  # pixels; with 48 x 4 = 192-pixel panels every side is a multiple of 16 (H.264 blocks)
FRAMES_PER_SECOND = 10  # the tasks' control period is 0.1 s: real time


def mp4_available() -> bool:
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def run_name(alpha: float, seed: int) -> str:
    return f"alpha={alpha:g}_seed={seed}"


def compose_frame(goal: np.ndarray, observation: np.ndarray, title: str, scale: int = 4) -> np.ndarray:
    """[TITLE_HEIGHT + H * scale, 2 * W * scale, 3] uint8: the title bar (up to two lines,
    split at a newline) over goal | observation."""
    if goal.shape != observation.shape or goal.ndim != 3 or goal.shape[-1] != 3:
        raise ValueError(f"goal {goal.shape} and observation {observation.shape} must both be [H, W, 3] images")
    panels = np.concatenate([goal, observation], axis=1).repeat(scale, axis=0).repeat(scale, axis=1)
    bar = Image.new("RGB", (panels.shape[1], TITLE_HEIGHT), (255, 255, 255))
    draw = ImageDraw.Draw(bar)
    for line_number, line in enumerate(title.split("\n")[:2]):
        draw.text((4, 2 + 14 * line_number), line, fill=(0, 0, 0))
    return np.concatenate([np.asarray(bar, np.uint8), panels.astype(np.uint8)], axis=0)


def episode_frames(goal, frames, title_prefix: str, metric_name: str, final_metric: float, scale: int = 4):
    """[T, ...] composed frames of one episode; the title names the episode's final metric."""
    second_line = f"goal | observed   {metric_name} {final_metric:.4f}"
    return [compose_frame(goal, frame, f"{title_prefix}  step {t}/{len(frames) - 1}\n{second_line}", scale)
            for t, frame in enumerate(frames)]


def write_video(path_without_suffix: str, frames: list[np.ndarray]) -> str:
    """Write frames as MP4 (or GIF without imageio-ffmpeg); returns the path written."""
    import imageio.v2 as imageio

    if mp4_available():
        path = path_without_suffix + ".mp4"
        with warnings.catch_warnings():
            # imageio-ffmpeg starts ffmpeg with fork + exec; JAX's warning about forking a
            # multithreaded process concerns children that keep running Python, not this one.
            warnings.filterwarnings("ignore", message="os.fork\\(\\) was called", category=RuntimeWarning)
            imageio.mimwrite(path, frames, fps=FRAMES_PER_SECOND, codec="libx264", quality=8, macro_block_size=16)
    else:
        path = path_without_suffix + ".gif"
        imageio.mimwrite(path, frames, duration=1.0 / FRAMES_PER_SECOND, loop=0)
    return path


def write_run_videos(folder: str, frames: np.ndarray, goals: np.ndarray, final_metric: np.ndarray, metric_name: str,
                     alphas, caption: str = "") -> list[str]:
    """One video per run (module docstring); returns the paths."""
    frames, goals, final_metric = np.asarray(frames), np.asarray(goals), np.asarray(final_metric)
    if frames.ndim != 7 or frames.dtype != np.uint8 or frames.shape[-1] != 3:
        raise ValueError(f"frames {frames.shape} {frames.dtype}: need [A, S, n, T, H, W, 3] uint8 images")
    if goals.shape != frames.shape[:3] + frames.shape[4:] or final_metric.shape != frames.shape[:3]:
        raise ValueError(f"goals {goals.shape} / final_metric {final_metric.shape} do not match frames {frames.shape}")
    os.makedirs(folder, exist_ok=True)
    paths = []
    for a, alpha in enumerate(alphas):
        for s in range(frames.shape[1]):
            composed = []
            for e in range(frames.shape[2]):
                prefix = f"{caption}alpha={alpha:g} seed {s}  episode {e + 1}/{frames.shape[2]}"
                composed += episode_frames(goals[a, s, e], frames[a, s, e], prefix, metric_name,
                                           float(final_metric[a, s, e]))
            paths.append(write_video(os.path.join(folder, run_name(alpha, s)), composed))
    return paths


def frame_strip(frames: np.ndarray, goal: np.ndarray, count: int = 8) -> np.ndarray:
    """[H, (count + 1) * W, 3] uint8: the goal, then `count` frames evenly spread over the
    episode (first and last included); an image of an episode for TensorBoard."""
    picks = np.unique(np.linspace(0, len(frames) - 1, count).round().astype(int))
    return np.concatenate([goal] + [frames[i] for i in picks], axis=1)
