"""The point-mass corridor as a goal-reaching RL environment (paper appendix E.5, Fig. 9).

Pure JAX (no physics engine, no images): the same API as `envs_mjx.base.GoalEnv`
(reset / reset_with_goal / step / begin_episode, `GoalEnvState`, `Goal`, a pluggable
`goal_source`), so `envs_mjx.base.start_next_episode` and the learner use it unchanged.
The geometry is `envs_mjx.pointmass`'s: the square [-1, 1]^2 minus the open block
(-0.5, 0.5)^2; the agent starts every episode at the bottom-left corner (-1, -1).

Dynamics (the paper states only "velocities with maximum speed of one"; the rest is ours):
    velocity  v = max_speed * a / max(1, ||a||),   a = clip(action, -1, 1)    (||v|| <= 1)
    position  p' = move_with_walls(p, dt * v): axis-separated collisions, x first then y;
              a coordinate that would enter the open block (or leave [-1, 1]) stops on the
              wall and the other coordinate still moves (the point slides along walls).
              |p' - p| <= dt * ||v|| always, and p' is valid whenever p is. (Projecting
              p + dt * v onto the valid set instead can jump up to twice the step near the
              block's corners.) dt * max_speed = 0.2 < 0.5, the block's half width.
    dt = 0.2 s, episode_length = 25 steps (the paper's Table 1 path length): at most 5 units
    of travel per episode, against 3.16 for the longest shortest path (corner to corner
    around the block).

Shapes for one environment (`jax.vmap` adds a leading [E]):
    state.obs, state.image, state.sim_state   [2] float32, the position (the observation IS
                                              the state; `image` holds it so code that
                                              stores `state.image` frames works unchanged)
    state.goal.sim_state, state.goal.image    [2] float32, the goal position
    state.pipeline_state                      None (no simulator)
    action                                    [2] float32 in [-1, 1]
    state.metrics                             distance (to the goal, []), success (distance
                                              < SUCCESS_RADIUS, our addition: the paper
                                              reports only the distance)
    state.reward                              -distance (the oracle state-space reward)
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import pointmass
from envs_mjx.base import Goal, GoalEnvState, GoalSource

SUCCESS_RADIUS = 0.1


@dataclasses.dataclass(frozen=True)
class PointMassConfig:
    """episode_length: steps per episode (25). dt: seconds per step (0.2).
    max_speed: the largest speed an action can command (1.0)."""

    episode_length: int = 25
    dt: float = 0.2
    max_speed: float = 1.0

    def __post_init__(self):
        if not isinstance(self.episode_length, int) or isinstance(self.episode_length, bool) or self.episode_length < 1:
            raise ValueError(f"PointMassConfig.episode_length={self.episode_length!r} must be an int >= 1")
        for name in ("dt", "max_speed"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"PointMassConfig.{name}={value!r} must be a finite float > 0")
        step = self.dt * self.max_speed
        if step >= pointmass.INNER_HALF_WIDTH:
            raise ValueError(
                f"PointMassConfig.dt * max_speed = {step!r} must be < {pointmass.INNER_HALF_WIDTH} "
                "(the block's half width), or one step could jump through the block")


def move_with_walls(position: jax.Array, displacement: jax.Array) -> jax.Array:
    """[2] valid position + [2] displacement -> [2] valid position (module docstring).

    Axis by axis: move, clip to the outer square; if that lands inside the open block
    (|x|, |y| < 0.5), stop on the block face on the side the point came from."""
    inner, outer = pointmass.INNER_HALF_WIDTH, pointmass.OUTER_HALF_WIDTH
    x, y = position[0], position[1]
    new_x = jnp.clip(x + displacement[0], -outer, outer)
    x_blocked = (jnp.abs(new_x) < inner) & (jnp.abs(y) < inner)
    new_x = jnp.where(x_blocked, jnp.where(x <= -inner, -inner, inner), new_x)
    new_y = jnp.clip(y + displacement[1], -outer, outer)
    y_blocked = (jnp.abs(new_y) < inner) & (jnp.abs(new_x) < inner)
    new_y = jnp.where(y_blocked, jnp.where(y <= -inner, -inner, inner), new_y)
    return jnp.stack([new_x, new_y]).astype(position.dtype)


class PointMassEnv:
    """Goal-reaching on the corridor; see the module docstring."""

    reset_free = False
    sim_state_size = 2
    action_dim = 2

    def __init__(self, config: PointMassConfig = PointMassConfig(), goal_source: GoalSource | None = None):
        if not isinstance(config, PointMassConfig):
            raise ValueError(f"config={config!r}: need a PointMassConfig")
        self.config = config
        self.goal_source: GoalSource = self.sample_goal if goal_source is None else goal_source

    # ----- brax-style properties -----------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return self.action_dim

    @property
    def image_shape(self) -> tuple[int]:
        """Shape of one observation frame ([2] float32 positions)."""
        return (2,)

    @property
    def dt(self) -> float:
        return self.config.dt

    # ----- goals ---------------------------------------------------------------------------
    @staticmethod
    def goal_at(position: jax.Array) -> Goal:
        position = jnp.asarray(position, jnp.float32)
        return Goal(sim_state=position, image=position)

    def sample_goal(self, rng: jax.Array) -> Goal:
        """A goal uniform over the valid set (the paper's evaluation distribution)."""
        return self.goal_at(pointmass.sample_uniform_valid(rng, 1)[0])

    def eval_goal_set(self, rng: jax.Array, num_goals: int) -> Goal:
        """`num_goals` evaluation goals uniform over the valid set; leaves [num_goals, 2]."""
        if not isinstance(num_goals, int) or num_goals < 1:
            raise ValueError(f"num_goals={num_goals!r} must be an int >= 1")
        return self.goal_at(pointmass.sample_uniform_valid(rng, num_goals))

    def goal_grid(self, cells: int) -> tuple[Goal, np.ndarray]:
        """A goal at the centre of every valid cell of a cells x cells grid over the arena
        (leaves [n, 2]) and the cells' ids ([n], `pointmass.grid_cell_ids`): the goals of a
        per-location heat map of the final distance (paper Fig. 9b)."""
        centres, ids = pointmass.valid_cell_centres(cells)
        return self.goal_at(centres), ids

    # ----- episodes ------------------------------------------------------------------------
    def _metrics(self, position: jax.Array, goal: Goal) -> dict[str, jax.Array]:
        distance = jnp.linalg.norm(position - goal.sim_state)
        return {"distance": distance, "success": (distance < SUCCESS_RADIUS).astype(jnp.float32)}

    def _state_at(self, position, goal: Goal, step_count, episode_id, rng, reward) -> GoalEnvState:
        metrics = self._metrics(position, goal)
        done = (step_count >= self.config.episode_length).astype(jnp.float32)
        return GoalEnvState(pipeline_state=None, obs=position, reward=reward, done=done, metrics=metrics,
                            info={}, image=position, sim_state=position, goal=goal,
                            step_count=step_count, episode_id=episode_id, rng=rng)

    def reset_with_goal(self, rng: jax.Array, goal: Goal) -> GoalEnvState:
        start = jnp.asarray(pointmass.START, jnp.float32)
        return self._state_at(start, goal, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), rng,
                              jnp.zeros((), jnp.float32))

    def reset(self, rng: jax.Array) -> GoalEnvState:
        rng, goal_key = jax.random.split(rng)
        return self.reset_with_goal(rng, self.goal_source(goal_key))

    def begin_episode(self, state: GoalEnvState, goal: Goal) -> GoalEnvState:
        """Next episode with `goal`, back at the start corner. Keeps state.rng."""
        start = jnp.asarray(pointmass.START, jnp.float32)
        return self._state_at(start, goal, jnp.zeros((), jnp.int32), state.episode_id + 1, state.rng,
                              jnp.zeros((), jnp.float32))

    def velocity(self, action: jax.Array) -> jax.Array:
        """[2] action -> [2] velocity with ||v|| <= max_speed."""
        action = jnp.clip(action, -1.0, 1.0)
        return self.config.max_speed * action / jnp.maximum(1.0, jnp.linalg.norm(action))

    def step(self, state: GoalEnvState, action: jax.Array) -> GoalEnvState:
        position = move_with_walls(state.sim_state, self.config.dt * self.velocity(action))
        step_count = state.step_count + 1
        distance = jnp.linalg.norm(position - state.goal.sim_state)
        return self._state_at(position, state.goal, step_count, state.episode_id, state.rng, -distance)
