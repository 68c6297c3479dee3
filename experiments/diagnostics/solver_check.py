"""How much the MJX solver's iteration limits change a task's physics.

    python -m experiments.diagnostics.solver_check --out DIR [--tasks door pusher pickup] [--envs 30]
        [--steps 100] [--reference 4,8] [--settings 4,4 4,3 4,2 8,8]

Each setting is `ITERATIONS,LINE_SEARCH` (EnvConfig.solver_iterations,
line_search_iterations). For each task, `--envs` envs from their reset states take the same
uniform random actions for `--steps` steps under the reference setting; then each setting
is compared with it in two ways, per sim_state dimension (hand and object coordinates):
    one_step_error   max over all steps and envs of |step(s_t) − s_{t+1}|: one env step
                     from every reference state (the solver's own error, no compounding)
    divergence       max |s_t − s_t'| between the reference rollout and the setting's own
                     rollout under the same actions (what a policy would see)
A setting equal to the reference repeats the comparison against itself (its one-step
error shows the noise floor of re-stepping from stored states). Writes
DIR/solver_check.json and prints one line per setting.
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import numpy as np

from envs_mjx.base import SOLVER_LIMIT_RANGE
from experiments.runner import cli
from skewfit_jax import runtime

TASKS = ("door", "pusher", "pickup")


def parse_setting(text: str) -> tuple[int, int]:
    """'4,8' -> (4, 8); argparse type."""
    try:
        iterations, line_search = (int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: need ITERATIONS,LINE_SEARCH, e.g. 4,8") from None
    return iterations, line_search


def make_env(task: str, setting: tuple[int, int]):
    import envs_mjx

    iterations, line_search = setting
    return envs_mjx.make(task, solver_iterations=iterations, line_search_iterations=line_search)


def rollouts(env, keys: jax.Array, actions: jax.Array):
    """(states before each step [E, T] GoalEnvState, sim_state after it [E, T, S])."""
    def roll(key, episode_actions):
        def step(state, action):
            next_state = env.step(state, action)
            return next_state, (state, next_state.sim_state)
        return jax.lax.scan(step, env.reset(key), episode_actions)[1]
    return jax.jit(jax.vmap(roll))(keys, actions)


def compare(env, reference_states, reference_next: np.ndarray, keys, actions) -> dict:
    """one_step_error and divergence [S] of env against the reference rollout."""
    restep = jax.jit(jax.vmap(jax.vmap(lambda state, action: env.step(state, action).sim_state)))
    one_step = np.abs(np.asarray(restep(reference_states, actions)) - reference_next).max(axis=(0, 1))
    _, own_next = rollouts(env, keys, actions)
    divergence = np.abs(np.asarray(own_next) - reference_next).max(axis=(0, 1))
    return {"one_step_error": one_step.tolist(), "divergence": divergence.tolist()}


def check_task(task: str, reference: tuple[int, int], settings: list[tuple[int, int]], num_envs: int,
               num_steps: int, seed: int) -> dict:
    reference_env = make_env(task, reference)
    keys = jax.random.split(jax.random.PRNGKey(seed), num_envs)
    actions = jax.random.uniform(jax.random.PRNGKey(seed + 1), (num_envs, num_steps, reference_env.action_size),
                                 minval=-1.0, maxval=1.0)
    reference_states, reference_next = rollouts(reference_env, keys, actions)
    reference_next = np.asarray(reference_next)
    rows = []
    for setting in settings:
        row = {"solver_iterations": setting[0], "line_search_iterations": setting[1],
               **compare(make_env(task, setting), reference_states, reference_next, keys, actions)}
        rows.append(row)
        print(f"[solver_check] {task} {setting[0]},{setting[1]} against {reference[0]},{reference[1]}: one-step error "
              f"max {max(row['one_step_error']):.2g}, divergence max {max(row['divergence']):.2g} "
              f"(per dim {', '.join(f'{v:.2g}' for v in row['divergence'])})", flush=True)
    config = reference_env.config
    return {"task": task, "n_substeps": config.n_substeps,
            "physics_timestep_s": config.physics_timestep_s, "sim_state_size": int(reference_next.shape[-1]),
            "reference": {"solver_iterations": reference[0], "line_search_iterations": reference[1]}, "rows": rows}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.diagnostics.solver_check", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--out", required=True)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--envs", type=int, default=30)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--reference", type=parse_setting, default=(4, 8), metavar="ITERATIONS,LINE_SEARCH")
    parser.add_argument("--settings", type=parse_setting, nargs="+", default=[(4, 4), (4, 3), (4, 2), (8, 8)],
                        metavar="ITERATIONS,LINE_SEARCH")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--matmul-precision", default="highest", choices=list(runtime.MATMUL_PRECISIONS))
    return parser


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    cli.require_at_least(parser, args, {"envs": 1, "steps": 1})
    low, high = SOLVER_LIMIT_RANGE
    for setting in [args.reference, *args.settings]:
        for name, value in zip(("solver_iterations", "line_search_iterations"), setting):
            if not low <= value <= high:
                parser.error(f"{name}={value} (in --reference / --settings): allowed range [{low}, {high}]")
    settings = runtime.configure_jax(args.matmul_precision)
    os.makedirs(args.out, exist_ok=True)
    report = {"envs": args.envs, "steps": args.steps, "seed": args.seed, "runtime": settings, "tasks": []}
    path = os.path.join(args.out, "solver_check.json")
    for task in args.tasks:
        report["tasks"].append(check_task(task, args.reference, args.settings, args.envs, args.steps, args.seed))
        with open(path, "w") as f:  # rewritten after every task
            json.dump(report, f, indent=1)
    print(f"[solver_check] wrote {path}", flush=True)
    return report


if __name__ == "__main__":
    main()
