"""Throughput of the MJX tasks: env steps per second, physics only and physics + rendering.

    python -m experiments.diagnostics.bench_envs --out DIR [--tasks pusher door pickup]
        [--batch-sizes 1 64 1024 4096] [--steps 50] [--repeats 3] [--matmul-precision highest]
        [--line-search-iterations 8 4]

For each task and batch size E, times a jitted lax.scan of `steps` vmapped env.step calls
(uniform random actions drawn inside the scan) on E envs, twice: with rendering (48x48
RGB per env per step, the training configuration) and without (config.render_images=False,
physics only). Reports compile time (trace + XLA compile of that scan), the median of
`repeats` timed runs after one warm-up run, env steps/s = E * steps / time, and the share of
step time spent rendering. No auto-reset is included (the learner begins episodes itself,
once per episode). Default batch sizes: 1 64 1024 4096 on an accelerator, 1 8 64 on CPU.
`--line-search-iterations` times each given limit of the solver's line search (EnvConfig's
line_search_iterations; default: the task's own) as rows of their own, in one run.
Writes DIR/bench_envs.json; prints progress. The persistent compilation cache is off unless
--cache-dir is given (a cache hit would hide the compile time being measured).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import platform
import statistics
import time

import jax

from envs_mjx import door, pickup, pusher
from skewfit_jax import runtime

TASKS = {"pusher": (pusher.PusherEnv, pusher.PusherConfig), "door": (door.DoorEnv, door.DoorConfig),
         "pickup": (pickup.PickupEnv, pickup.PickupConfig)}


def make_stepper(env, batch_size: int, num_steps: int):
    """jitted (states [E], key) -> states after num_steps random-action steps."""

    def run(states, key):
        def one_step(states, step_key):
            actions = jax.random.uniform(step_key, (batch_size, env.action_size), minval=-1.0, maxval=1.0)
            return jax.vmap(env.step)(states, actions), None

        states, _ = jax.lax.scan(one_step, states, jax.random.split(key, num_steps))
        return states

    return jax.jit(run, donate_argnums=0)


def time_configuration(env, batch_size: int, num_steps: int, repeats: int) -> dict:
    """Compile and time one (env, E) configuration; returns seconds and steps/s."""
    keys = jax.random.split(jax.random.PRNGKey(0), batch_size)
    states = jax.block_until_ready(jax.jit(jax.vmap(env.reset))(keys))
    stepper = make_stepper(env, batch_size, num_steps)
    start = time.perf_counter()
    compiled = stepper.lower(states, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - start
    states = jax.block_until_ready(compiled(states, jax.random.PRNGKey(2)))  # warm-up
    run_times = []
    for repeat in range(repeats):
        start = time.perf_counter()
        states = jax.block_until_ready(compiled(states, jax.random.PRNGKey(3 + repeat)))
        run_times.append(time.perf_counter() - start)
    median = statistics.median(run_times)
    return dict(compile_s=compile_s, run_s=run_times, median_run_s=median,
                steps_per_s=batch_size * num_steps / median)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--out", required=True, help="directory for bench_envs.json")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=None)
    parser.add_argument("--steps", type=int, default=50, help="env steps per timed run (one Pusher episode)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--matmul-precision", default="highest", choices=runtime.MATMUL_PRECISIONS)
    parser.add_argument("--cache-dir", default=None, help="persistent compilation cache (off by default)")
    parser.add_argument("--line-search-iterations", nargs="+", type=int, default=None, metavar="N",
                        help="time each of these line-search limits (default: the task's own)")
    args = parser.parse_args(argv)
    for name in ("steps", "repeats"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')}={getattr(args, name)}: need >= 1")

    jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
    environment = runtime.environment_record()
    backend = environment["backend"]
    batch_sizes = args.batch_sizes or ([1, 8, 64] if backend == "cpu" else [1, 64, 1024, 4096])
    if any(size < 1 for size in batch_sizes):
        raise ValueError(f"--batch-sizes={batch_sizes}: need sizes >= 1")
    os.makedirs(args.out, exist_ok=True)
    # backend / devices / device_kind / jax_version / mujoco_version / matmul_precision repeat
    # fields of `runtime`; they stay at the top for existing readers
    report = dict(
        backend=backend, devices=environment["devices"], device_kind=environment["device_kinds"][0],
        jax_version=environment["jax_version"], mujoco_version=environment["package_versions"]["mujoco"],
        platform=platform.platform(), matmul_precision=args.matmul_precision, steps_per_run=args.steps,
        repeats=args.repeats, batch_sizes=batch_sizes,
        runtime=dict(matmul_precision=args.matmul_precision, compilation_cache_dir=args.cache_dir, **environment),
        results=[])
    path = os.path.join(args.out, "bench_envs.json")
    for name, line_search_iterations in itertools.product(args.tasks, args.line_search_iterations or [None]):
        env_class, config_class = TASKS[name]
        config = config_class() if line_search_iterations is None else config_class(
            line_search_iterations=line_search_iterations)
        env = env_class(config)
        physics_env = env_class(dataclasses.replace(config, render_images=False))
        for batch_size in batch_sizes:
            row = dict(task=name, batch_size=batch_size, n_substeps=config.n_substeps,
                       physics_timestep_s=config.physics_timestep_s, solver_iterations=config.solver_iterations,
                       line_search_iterations=config.line_search_iterations,
                       drawn_geoms=len(env.renderer.geom_ids))
            tag = f"{name} E={batch_size} ls={config.line_search_iterations}"
            for label, which in (("physics", physics_env), ("physics_render", env)):
                print(f"[bench_envs] {tag} {label}: compiling...", flush=True)
                row[label] = time_configuration(which, batch_size, args.steps, args.repeats)
                print(f"[bench_envs] {tag} {label}: compile {row[label]['compile_s']:.1f}s, "
                      f"{row[label]['steps_per_s']:,.0f} env steps/s", flush=True)
            physics_time, total_time = row["physics"]["median_run_s"], row["physics_render"]["median_run_s"]
            row["render_share_of_step_time"] = max(total_time - physics_time, 0.0) / total_time
            report["results"].append(row)
            with open(path, "w") as f:  # rewritten after every configuration
                json.dump(report, f, indent=2)
    print(f"[bench_envs] wrote {path}", flush=True)
    return report


if __name__ == "__main__":
    main()
