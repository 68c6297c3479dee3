"""Evaluation goal sets (docs/settings.md, 'Environments', 'Evaluation'): goal sim-states and their
observations, leaves [G, ...].

Asks the environment what it provides, in this order:
  env.eval_goal_set(rng, G) -> Goal            (the point-mass: uniform valid positions)
  env.eval_goal_candidate(rng) -> (qpos, ctrl, valid)   (Pusher, Door)
  env.sample_goal_configuration(rng) -> (qpos, ctrl, valid)   (Pickup: its docstring calls
                                                 it "the evaluation mixture", 75 % in the air)
and renders each configuration at rest with `env.goal_from_data(env.data_from_configuration(...))`.
Every candidate must be valid; an invalid one raises instead of being kept or replaced.
"""

from __future__ import annotations

import jax
import numpy as np

from envs_mjx.base import Goal


def make_eval_goal_set(env, rng: jax.Array, num_goals: int) -> Goal:
    if not isinstance(num_goals, int) or isinstance(num_goals, bool) or num_goals < 1:
        raise ValueError(f"num_goals={num_goals!r} must be an int >= 1")
    if hasattr(env, "eval_goal_set"):
        return env.eval_goal_set(rng, num_goals)
    candidate = getattr(env, "eval_goal_candidate", None) or env.sample_goal_configuration

    def one(key):
        qpos, ctrl, valid = candidate(key)
        return env.goal_from_data(env.data_from_configuration(qpos, ctrl)), valid

    goals, valid = jax.jit(jax.vmap(one))(jax.random.split(rng, num_goals))
    valid = np.asarray(valid)
    if not valid.all():
        raise ValueError(f"{int((~valid).sum())} of {num_goals} evaluation goal candidates of "
                         f"{type(env).__name__} are invalid (first: index {int(np.flatnonzero(~valid)[0])})")
    return goals
