"""What a task is, and how the command line's settings reach its learner config.

A task module (`experiments.runner.presets` for the image tasks, `experiments.pointmass`)
builds a `Task` from the parsed arguments; the settings the command line can change in a
task's `LearnerConfig` (--num-envs, --iterations-per-eval) are applied
here, with the refusals that go with them, before the task reaches `host_loop.run`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from experiments.runner.final_outputs import FINAL_GOAL_SET_KEY
from skewfit_jax.learner_config import LearnerConfig
from skewfit_jax.observation_models import ObservationModel
from skewfit_jax.sac import SACConfig


@dataclasses.dataclass
class Task:
    """What a task module provides. total_env_steps: per run; a multiple of the env steps
    of one chunk. headline_metric: an evaluation metric name (e.g. "final_puck_distance").
    final_goal_set: goals that --seed does not move, each scored once per run from fresh envs
    after the last chunk (`final_outputs.final_goal_set_evaluation`), its note saying which."""

    name: str
    env: Any
    model: ObservationModel
    learner_config: LearnerConfig
    sac_config: SACConfig
    eval_goals: Any
    total_env_steps: int
    headline_metric: str
    plot_goal_samples: Callable[[str, np.ndarray, list[float]], None]
    buffer_metrics: Callable | None = None
    eval_goal_sampler: Callable | None = None
    num_goal_samples: int = 16
    final_goal_set: Any = None  # Goal leaves [n, ...]: every goal scored once per run at the end (None: not)
    final_goal_set_note: str = ""
    protocol: dict | None = None
    notes: dict = dataclasses.field(default_factory=dict)


FINAL_GOALS = {"paper": 100, "quick": 20}  # --final-goals' default per preset


def final_goal_set_of(env, args, env_outside_jax: bool = False):
    """(goals [n] or None, note) of `Task.final_goal_set`: --final-goals N (default
    FINAL_GOALS[preset]; 0: none) goals of the env's evaluation sampler, drawn with the key
    `final_outputs.FINAL_GOAL_SET_KEY`, the same whatever --seed is. An env outside JAX has
    none by default (its drivers are a fixed number of slots) and refuses N > 0."""
    import jax

    from skewfit_jax.eval_goals import make_eval_goal_set

    requested = getattr(args, "final_goals", None)
    count = (0 if env_outside_jax else FINAL_GOALS[args.preset]) if requested is None else requested
    if count < 0:
        raise ValueError(f"--final-goals={count} must be >= 0 (0: no final goal set)")
    if env_outside_jax and count:
        raise ValueError(f"--final-goals={count}: an env outside JAX runs a fixed number of driver slots, not "
                         "fresh envs per goal; leave it out (python -m experiments.evaluate RUN_DIR --episodes N "
                         "runs fresh episodes after the run)")
    if count == 0:
        return None, ""
    goals = make_eval_goal_set(env, jax.random.PRNGKey(FINAL_GOAL_SET_KEY), count)
    return goals, (f"{count} goals of the env's evaluation sampler (key {FINAL_GOAL_SET_KEY}, the same for every "
                   "--seed), one episode each per run from fresh envs, deterministic policy")


def checkpoint_every_of(args) -> int | None:
    """Chunks between checkpoints: --checkpoint-every, 1 for quick presets, else None (by time)."""
    return getattr(args, "checkpoint_every", None) or (1 if args.preset == "quick" else None)


def override_learner_config(config: LearnerConfig, args) -> LearnerConfig:
    """Apply --num-envs / --iterations-per-eval; validated again by LearnerConfig."""
    changes = {}
    if args.num_envs is not None:
        changes["num_envs"] = args.num_envs
    if args.iterations_per_eval is not None:
        changes["iterations_per_evaluation"] = args.iterations_per_eval
    try:
        return dataclasses.replace(config, **changes)
    except ValueError as error:
        raise SystemExit(f"invalid configuration: {error}") from None


def jsonable(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, (np.integer, int, bool, str)) or value is None:
        return value.item() if isinstance(value, np.generic) else value
    return repr(value)
