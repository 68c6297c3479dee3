"""What the learner needs of an environment: `GoalEnvProtocol`.

The MJX tasks (`envs_mjx.base.GoalEnv` subclasses: door, pusher, pickup) and the point-mass
corridor (`envs_mjx.pointmass_env.PointMassEnv`, no physics engine) both meet it, and a new
environment only has to meet it too. All methods are pure functions of arrays, so the
learner can `jit` and `vmap` them.

Shapes for one environment (the learner vmaps over [E] envs):
    state.obs          [*O]: [H, W, 3] uint8 image, or [D] float32 state
    state.metrics      dict of [] float32, the task's metrics at the current step
    state.goal         Goal(sim_state [S], image [*O])
    action             [A] float32 in [-1, 1]
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax

from envs_mjx.base import Goal, GoalEnvState

__all__ = ["Goal", "GoalEnvProtocol", "GoalEnvState"]


@runtime_checkable
class GoalEnvProtocol(Protocol):
    config: Any  # a frozen dataclass with at least `episode_length`

    @property
    def action_size(self) -> int: ...

    def reset(self, rng: jax.Array) -> GoalEnvState:
        """A fresh environment at its start state, with a goal from its goal source."""

    def step(self, state: GoalEnvState, action: jax.Array) -> GoalEnvState:
        """One control step; updates obs, metrics and step_count."""

    def begin_episode(self, state: GoalEnvState, goal: Goal) -> GoalEnvState:
        """The next episode towards `goal` (a reset-free task keeps its simulator state)."""

    def sample_goal(self, rng: jax.Array) -> Goal:
        """A goal from the task's goal space (evaluation goal sets and fresh goals use it)."""
