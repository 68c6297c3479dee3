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


SPEED_OPTIONS = ("full_buffer_chunk_size", "scan_unroll", "flat_optimizer_state", "vae_matmul_precision",
                 "refresh_matmul_precision")  # the command line's (`presets.apply_speed_options`), None: preset's


def paper_task(task_name: str, num_envs: int | None, conv_implementation: str = "matmul",
               density_dtype: str = "float32", method: str = "skewfit", sac_matmul_precision: str | None = None,
               **speed_options):
    """The task's `--preset paper --protocol paper` Task, as its command line builds it
    (with `--method method`: experiments/runner/methods.py; `--sac-matmul-precision`; and
    `SPEED_OPTIONS` as keywords, e.g. full_buffer_chunk_size=8192, flat_optimizer_state="on")."""
    unknown = sorted(set(speed_options) - set(SPEED_OPTIONS))
    if unknown:
        raise ValueError(f"paper_task: unknown options {unknown}; allowed {SPEED_OPTIONS}")
    options = {name: speed_options.get(name) for name in SPEED_OPTIONS}
    options["flat_optimizer_state"] = options["flat_optimizer_state"] or "off"
    args = argparse.Namespace(preset="paper", num_envs=num_envs, iterations_per_eval=None, seed=0, env_steps=None,
                              vae_loss="release_as_run", beta=None, vae_conv_implementation=conv_implementation,
                              protocol="paper", density_dtype=density_dtype, method=method,
                              sac_matmul_precision=sac_matmul_precision, **options)
    return task_module(task_name).build_task(args)
