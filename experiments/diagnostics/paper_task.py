"""The task's paper program as its command line builds it, for the diagnostics that measure it.

    task = paper_task("door", num_envs)      the `--preset paper --protocol paper` Task

`bench_learner` times that program and `program_census` counts what it is made of; both take
the task from here (and `TASKS`, the tasks they accept), so neither imports the other for it.
"""

from __future__ import annotations

import argparse

TASKS = ("door", "pusher", "pickup")


def task_module(name: str):
    import importlib

    return importlib.import_module(f"experiments.{name}")


def paper_task(task_name: str, num_envs: int | None, conv_implementation: str = "matmul",
               density_dtype: str = "float32", method: str = "skewfit", sac_matmul_precision: str | None = None):
    """The task's `--preset paper --protocol paper` Task, as its command line builds it
    (with `--method method`: experiments/runner/methods.py; `--sac-matmul-precision`)."""
    args = argparse.Namespace(preset="paper", num_envs=num_envs, iterations_per_eval=None, seed=0, env_steps=None,
                              vae_loss="release_as_run", beta=None, vae_conv_implementation=conv_implementation,
                              protocol="paper", density_dtype=density_dtype, method=method,
                              sac_matmul_precision=sac_matmul_precision)
    return task_module(task_name).build_task(args)
