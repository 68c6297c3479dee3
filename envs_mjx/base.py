"""Goal-conditioned MJX environments (field names follow brax's `State`, so
`envs_mjx.brax_compat` can hand them to brax's trainers; nothing here imports brax).

An environment is a small object with pure methods; nothing in it is mutated after
construction, so every method can be `jax.jit`-ed and `jax.vmap`-ed:

  env.reset(rng)                     -> GoalEnvState    (fresh simulator, goal from env.goal_source)
  env.reset_with_goal(rng, goal)     -> GoalEnvState
  env.step(state, action)            -> GoalEnvState    (action [A] in [-1, 1], clipped)
  env.begin_episode(state, goal)     -> GoalEnvState    (next episode; a reset-free task keeps
                                                         its simulator state, only the goal changes)
  start_next_episode(env, state, goal_source) -> GoalEnvState  (draws the goal from state.rng)

Shapes for one environment (`jax.vmap` adds a leading [E]):
  state.pipeline_state   mjx.Data
  state.image            [H, W, 3] uint8 (48 x 48 by default); observation="sim_state": [S] float32,
                         the simulator state (nothing is rendered)
  state.sim_state        [S] float32, the task's simulator state used for metrics
                         (Door [hand xyz, angle], Pusher [hand xy, puck xy],
                          Pickup [hand xyz, cube xyz])
  state.goal.sim_state   [S] float32;  state.goal.image like state.image
  state.obs              observation="image": the image [H, W, 3] uint8;
                         observation="state": concat(sim_state, goal.sim_state) [2S] float32
                         (brax's trainers: the goal is part of the observation);
                         observation="sim_state": the sim_state [S] float32, which is also what
                         state.image and goal.image hold (the point mass's convention: code that
                         stores frames and encodes goal images runs unchanged on states)
  state.reward, .done    [] float32 (brax convention); reward = -task distance (an oracle
                         state-space reward for sanity checks; Skew-Fit computes its own)
  state.step_count       [] int32, steps taken in the current episode
  state.episode_id       [] int32, 0 for the first episode, +1 at every begin_episode
  state.rng              [2] uint32, the key that draws the next episode's goal
  state.metrics          dict of [] float32, the task metrics at the current step

`done` is 1 when step_count reaches config.episode_length (a time limit: the tasks never
terminate). Nothing here resets automatically; `brax_compat.GoalAutoResetWrapper` does, drawing a NEW
goal for every episode (brax's and Playground's AutoResetWrapper instead restore a cached
first state, which would repeat one goal forever); it lives in `envs_mjx.brax_compat`.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs_mjx import render as render_lib

OBSERVATION_MODES = ("image", "state", "sim_state")


@struct.dataclass
class Goal:
    """One goal: the simulator state to reach [S] float32 and its rendered image [H, W, 3] uint8."""

    sim_state: jax.Array
    image: jax.Array


GoalSource = Callable[[jax.Array], Goal]  # rng key -> Goal (pure; vmap it for batches)


@struct.dataclass(kw_only=True)
class GoalEnvState:
    """One env's state (shapes in the module docstring). The first six fields are brax
    `State`'s (pipeline_state = mjx.Data, or None without a simulator), the rest goal data."""

    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict = struct.field(default_factory=dict)
    info: dict = struct.field(default_factory=dict)
    image: jax.Array
    sim_state: jax.Array
    goal: Goal
    step_count: jax.Array
    episode_id: jax.Array
    rng: jax.Array


SOLVER_LIMIT_RANGE: tuple[int, int] = (1, 100)  # allowed solver_iterations / line_search_iterations


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static settings shared by the tasks; each task subclasses it with the paper's defaults.

    episode_length: steps per episode (the paper's path length).
    control_period_s: simulated seconds per env step.
    physics_timestep_s: MuJoCo timestep; control_period_s / physics_timestep_s must be an
      integer, the number of physics substeps per env step.
    solver_iterations: the Newton constraint solver's iteration limit per substep (MuJoCo's
      opt.iterations; it stops earlier once converged).
    line_search_iterations: the line search's iteration limit per solver iteration
      (opt.ls_iterations). Under vmap every one of them runs (MJX's line search is a scan
      whose finished iterations still compute both branches), so this limit is work done
      on every substep; 4 and 8 give the same states to 7e-6 on these scenes
      (docs/scenes.md, "Solver settings").
    action_scale_m: metres the hand target moves per step at |action| = 1.
    observation: "image" (uint8 frame), "state" (sim_state ++ goal sim_state, float32) or
      "sim_state" (the sim_state, float32, held in the image fields too; nothing rendered).
    render_images: False skips rendering (images and goal images are all-zero uint8 of the
      right shape); for state-based sanity runs and physics-only benchmarks.
    camera: the fixed camera of the task.
    """

    episode_length: int = 50
    control_period_s: float = 0.1
    physics_timestep_s: float = 0.02
    solver_iterations: int = 4
    line_search_iterations: int = 4
    action_scale_m: float = 0.02
    observation: str = "image"
    render_images: bool = True
    camera: render_lib.Camera = render_lib.Camera(pos=(0.0, 0.0, 1.0), lookat=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))

    def __post_init__(self):
        if not isinstance(self.episode_length, (int, np.integer)) or self.episode_length < 1:
            raise ValueError(f"episode_length={self.episode_length!r}: need an int >= 1")
        if not 0.0 < self.physics_timestep_s <= 0.05:
            raise ValueError(f"physics_timestep_s={self.physics_timestep_s!r}: allowed range (0, 0.05]")
        if not 0.0 < self.control_period_s <= 1.0:
            raise ValueError(f"control_period_s={self.control_period_s!r}: allowed range (0, 1]")
        ratio = self.control_period_s / self.physics_timestep_s
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(
                f"control_period_s={self.control_period_s!r} / physics_timestep_s={self.physics_timestep_s!r} "
                f"= {ratio:.6g}: must be an integer >= 1 (the number of physics substeps)")
        for name in ("solver_iterations", "line_search_iterations"):
            value = getattr(self, name)
            low, high = SOLVER_LIMIT_RANGE
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
                raise ValueError(f"{name}={value!r}: need an int in [{low}, {high}]")
        if not 0.0 < self.action_scale_m <= 0.1:
            raise ValueError(f"action_scale_m={self.action_scale_m!r}: allowed range (0, 0.1]")
        if self.observation not in OBSERVATION_MODES:
            raise ValueError(f"observation={self.observation!r}: allowed values {OBSERVATION_MODES}")
        if not isinstance(self.camera, render_lib.Camera):
            raise ValueError(f"camera={self.camera!r}: need an envs_mjx.render.Camera")

    @property
    def n_substeps(self) -> int:
        return int(round(self.control_period_s / self.physics_timestep_s))


def move_target(target: jax.Array, action: jax.Array, scale: float, low: np.ndarray, high: np.ndarray) -> jax.Array:
    """New hand target [k] = clip(target + scale * clip(action, -1, 1), low, high)."""
    return jnp.clip(target + scale * jnp.clip(action, -1.0, 1.0), low, high)


def first_valid(valid: jax.Array) -> jax.Array:
    """Index [] int32 of the first True in valid [K] (0 if none; callers document that case)."""
    return jnp.argmax(valid).astype(jnp.int32)


class GoalEnv(abc.ABC):
    """Base of the MJX goal-reaching tasks. Subclasses provide the scene and the task maps.

    Subclass contract (all pure functions of arrays, no Python state):
      scene_xml() -> str                     the MJCF (boxes, spheres, capsules, planes)
      initial_qpos_ctrl() -> (qpos, ctrl)    numpy start state of a fresh simulator
      action_to_ctrl(ctrl, action) -> ctrl   new actuator targets [nu] (hand confined to its box)
      sim_state_of(data) -> [S]
      task_metrics(sim_state, goal_sim_state, prev_metrics, step_count) -> dict of []
      reward_of(metrics) -> []
      sample_goal_configuration(rng) -> (qpos [nq], ctrl [nu], valid [])  a goal-space state
      reset_free: bool                       Door: True (episodes keep the simulator state)
    """

    reset_free: bool = False
    sim_state_size: int = 0
    action_dim: int = 0

    def __init__(self, config: EnvConfig, goal_source: GoalSource | None = None):
        self.config = config
        self.mj_model = mujoco.MjModel.from_xml_string(self.scene_xml())
        self.mj_model.opt.timestep = config.physics_timestep_s
        self.mj_model.opt.iterations = config.solver_iterations
        self.mj_model.opt.ls_iterations = config.line_search_iterations
        self.mjx_model = mjx.put_model(self.mj_model)
        self.renderer = render_lib.make_renderer(self.mj_model, config.camera)
        qpos, ctrl = self.initial_qpos_ctrl()
        mj_data = mujoco.MjData(self.mj_model)
        mj_data.qpos[:] = qpos
        mj_data.ctrl[:] = ctrl
        mujoco.mj_forward(self.mj_model, mj_data)
        self._initial_data = mjx.put_data(self.mj_model, mj_data)
        self.goal_source: GoalSource = self.sample_goal if goal_source is None else goal_source

    # ----- subclass contract -------------------------------------------------------------
    @abc.abstractmethod
    def scene_xml(self) -> str: ...

    @abc.abstractmethod
    def initial_qpos_ctrl(self) -> tuple[np.ndarray, np.ndarray]: ...

    @abc.abstractmethod
    def action_to_ctrl(self, ctrl: jax.Array, action: jax.Array) -> jax.Array: ...

    @abc.abstractmethod
    def sim_state_of(self, data: mjx.Data) -> jax.Array: ...

    @abc.abstractmethod
    def task_metrics(self, sim_state: jax.Array, goal_sim_state: jax.Array,
                     prev_metrics: Mapping[str, jax.Array] | None, step_count: jax.Array) -> dict[str, jax.Array]: ...

    @abc.abstractmethod
    def reward_of(self, metrics: Mapping[str, jax.Array]) -> jax.Array: ...

    @abc.abstractmethod
    def sample_goal_configuration(self, rng: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]: ...

    # ----- sizes ------------------------------------------------------------------------
    @property
    def observation_size(self):
        obs = jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs
        return obs.shape[-1] if self.config.observation == "state" else obs.shape

    @property
    def action_size(self) -> int:
        return self.action_dim

    @property
    def dt(self) -> float:
        return self.config.control_period_s

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return (self.config.camera.height, self.config.camera.width, 3)

    # ----- physics and rendering ---------------------------------------------------------
    def physics_step(self, data: mjx.Data, new_ctrl: jax.Array) -> mjx.Data:
        """Advance one control period. The actuator targets move linearly from data.ctrl to
        new_ctrl over the substeps (a trajectory interpolator, as arm controllers do), which
        keeps hand speeds at ~action_scale / control_period and contacts shallow."""
        n = self.config.n_substeps
        start_ctrl = data.ctrl

        def substep(d, k):
            d = d.replace(ctrl=start_ctrl + (k + 1.0) / n * (new_ctrl - start_ctrl))
            return mjx.step(self.mjx_model, d), None

        data, _ = jax.lax.scan(substep, data, jnp.arange(n, dtype=jnp.float32))
        # mjx.step leaves positions of the geoms from before the last integration; refresh
        # them so image and sim_state describe the same instant.
        return mjx.kinematics(self.mjx_model, data)

    def render(self, data: mjx.Data) -> jax.Array:
        """[H, W, 3] uint8 frame of data (zeros when config.render_images is False)."""
        if not self.config.render_images:
            return jnp.zeros(self.image_shape, jnp.uint8)
        return self.renderer.render(data)

    def initial_sim_state(self) -> np.ndarray:
        """[S] float32: the sim_state of a fresh simulator (the task's start state)."""
        return np.asarray(self.sim_state_of(self._initial_data), np.float32)

    def frame(self, data: mjx.Data) -> jax.Array:
        """What state.image and a goal's image hold: the rendered frame [H, W, 3] uint8, or
        with observation "sim_state" the simulator state [S] float32."""
        if self.config.observation == "sim_state":
            return self.sim_state_of(data)
        return self.render(data)

    def data_from_configuration(self, qpos: jax.Array, ctrl: jax.Array) -> mjx.Data:
        """mjx.Data at rest at qpos [nq] with actuator targets ctrl [nu] (kinematics, contacts)."""
        data = self._initial_data.replace(qpos=qpos, qvel=jnp.zeros_like(self._initial_data.qvel), ctrl=ctrl)
        return mjx.forward(self.mjx_model, data)

    def goal_from_data(self, data: mjx.Data) -> Goal:
        return Goal(sim_state=self.sim_state_of(data), image=self.frame(data))

    def sample_goal(self, rng: jax.Array) -> Goal:
        """The default goal source: a state from the task's goal space, consistent by
        construction (see each task's sample_goal_configuration), and its image."""
        qpos, ctrl, _ = self.sample_goal_configuration(rng)
        return self.goal_from_data(self.data_from_configuration(qpos, ctrl))

    # ----- episodes ----------------------------------------------------------------------
    def _observation(self, image: jax.Array, sim_state: jax.Array, goal: Goal):
        if self.config.observation != "state":
            return image
        return jnp.concatenate([sim_state, goal.sim_state]).astype(jnp.float32)

    def _episode_start_fields(self, data: mjx.Data, goal: Goal) -> dict[str, Any]:
        sim_state = self.sim_state_of(data)
        image = self.frame(data)
        step_count = jnp.zeros((), jnp.int32)
        metrics = self.task_metrics(sim_state, goal.sim_state, None, step_count)
        return dict(pipeline_state=data, obs=self._observation(image, sim_state, goal),
                    reward=jnp.zeros((), jnp.float32), done=jnp.zeros((), jnp.float32),
                    metrics=metrics, image=image, sim_state=sim_state, goal=goal, step_count=step_count)

    def reset_with_goal(self, rng: jax.Array, goal: Goal) -> GoalEnvState:
        """A fresh simulator at the task's start state, episode 0, pursuing `goal`."""
        fields = self._episode_start_fields(self._initial_data, goal)
        return GoalEnvState(**fields, info={}, episode_id=jnp.zeros((), jnp.int32), rng=rng)

    def reset(self, rng: jax.Array) -> GoalEnvState:
        rng, goal_key = jax.random.split(rng)
        return self.reset_with_goal(rng, self.goal_source(goal_key))

    def begin_episode(self, state: GoalEnvState, goal: Goal) -> GoalEnvState:
        """Next episode with `goal`. Reset-free tasks keep the simulator (hand, door) as it is;
        the others return it to the start state. Keeps state.rng and state.info."""
        data = state.pipeline_state if self.reset_free else self._initial_data
        fields = self._episode_start_fields(data, goal)
        fields["metrics"] = {**state.metrics, **fields["metrics"]}  # keep keys wrappers added
        return state.replace(**fields, episode_id=state.episode_id + 1)

    def step(self, state: GoalEnvState, action: jax.Array) -> GoalEnvState:
        data = state.pipeline_state
        data = self.physics_step(data, self.action_to_ctrl(data.ctrl, action))
        sim_state = self.sim_state_of(data)
        image = self.frame(data)
        step_count = state.step_count + 1
        metrics = {**state.metrics, **self.task_metrics(sim_state, state.goal.sim_state, state.metrics, step_count)}
        done = (step_count >= self.config.episode_length).astype(jnp.float32)
        return state.replace(pipeline_state=data, obs=self._observation(image, sim_state, state.goal),
                             reward=self.reward_of(metrics).astype(jnp.float32), done=done,
                             metrics=metrics, image=image, sim_state=sim_state, step_count=step_count)


def start_next_episode(env: GoalEnv, state: GoalEnvState, goal_source: GoalSource | None = None) -> GoalEnvState:
    """One env: split state.rng, draw a new goal from goal_source (default env.goal_source)
    and begin the next episode with it."""
    goal_source = env.goal_source if goal_source is None else goal_source
    rng, goal_key = jax.random.split(state.rng)
    return env.begin_episode(state.replace(rng=rng), goal_source(goal_key))


def goal_set_source(goal_set: Goal) -> GoalSource:
    """A goal source that picks uniformly from a presampled set (leaves with leading [N])."""
    size = goal_set.sim_state.shape[0]

    def source(rng: jax.Array) -> Goal:
        return index_goal(goal_set, jax.random.randint(rng, (), 0, size))

    return source


def index_goal(goal_set: Goal, index) -> Goal:
    """Goal number `index` of a presampled set."""
    return jax.tree.map(lambda leaf: leaf[index], goal_set)


GoalCandidateFn = Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array, jax.Array]]
# (rng, group [] int32) -> qpos [nq], ctrl [nu], valid []


def make_settled_goal_set(env: GoalEnv, key: jax.Array, group_sizes: tuple[int, ...], candidate_fn: GoalCandidateFn,
                          settle_steps: int = 5, tolerance: float = 0.003, oversample: int = 2) -> Goal:
    """Goals [sum(group_sizes)] from states the simulator actually holds still in.

    For each group g (e.g. Pickup: 0 = cube in the air, 1 = on the table) draws
    oversample * group_sizes[g] candidates with candidate_fn(rng, g), puts each at rest
    (mjx.forward), holds its actuator targets for settle_steps env steps, and keeps, in draw
    order, the first group_sizes[g] candidates that were valid and whose sim_state moved by
    at most `tolerance` (metres / radians) while settling. Each goal is the SETTLED state and
    its rendered image; groups follow each other in order. One compiled program for all
    groups and every set of the env (`SETTLE_BATCH` candidates a call); deterministic for a fixed key. Raises ValueError when a group falls short.
    """
    if not group_sizes or any(not isinstance(n, (int, np.integer)) or n < 0 for n in group_sizes) or sum(group_sizes) < 1:
        raise ValueError(f"group_sizes={group_sizes!r}: need ints >= 0 with a positive sum")
    if not isinstance(settle_steps, (int, np.integer)) or settle_steps < 1:
        raise ValueError(f"settle_steps={settle_steps!r}: need an int >= 1")
    if not isinstance(oversample, (int, np.integer)) or oversample < 1:
        raise ValueError(f"oversample={oversample!r}: need an int >= 1")

    groups = np.repeat(np.arange(len(group_sizes), dtype=np.int32), [oversample * n for n in group_sizes])
    keys = np.asarray(jax.random.split(key, groups.size))
    try:
        settle = _settle_program(env, candidate_fn, int(settle_steps), float(tolerance))
    except TypeError:  # an env or candidate function that is not hashable: a program of its own
        settle = _settle_program.__wrapped__(env, candidate_fn, int(settle_steps), float(tolerance))
    passed, goals = [], []
    for first in range(0, groups.size, SETTLE_BATCH):  # one compiled shape for every set size
        ids = np.minimum(np.arange(first, first + SETTLE_BATCH), groups.size - 1)  # the last batch padded
        batch_passed, batch_goals = jax.device_get(settle(keys[ids], groups[ids]))
        passed.append(batch_passed)
        goals.append(batch_goals)
    passed = np.concatenate(passed)[:groups.size]
    goals = jax.tree.map(lambda *parts: np.concatenate(parts)[:groups.size], *goals)
    chosen = []
    for group, size in enumerate(group_sizes):
        kept = np.flatnonzero(passed & (groups == group))
        if kept.size < size:
            raise ValueError(f"group_sizes[{group}]={size}: only {kept.size} of {oversample * size} candidates "
                             f"settled within tolerance={tolerance}; raise oversample={oversample}")
        chosen.append(kept[:size])
    chosen = np.concatenate(chosen)
    return jax.tree.map(lambda leaf: jnp.asarray(leaf[chosen]), goals)


SETTLE_BATCH = 200  # candidates per call of the settling program (a paper set: 100 goals × oversample 2)


@functools.lru_cache(maxsize=16)
def _settle_program(env: GoalEnv, candidate_fn: GoalCandidateFn, settle_steps: int, tolerance: float) -> Callable:
    """jit(vmap(settle one candidate)): (keys [n], groups [n]) -> (passed [n], Goal [n]), one
    program per env, candidate function and settling (both goal sets of a run share it)."""
    def settle_one(rng, group):
        qpos, ctrl, valid = candidate_fn(rng, group)
        data = env.data_from_configuration(qpos, ctrl)
        before = env.sim_state_of(data)
        data = jax.lax.fori_loop(0, settle_steps, lambda _, d: env.physics_step(d, d.ctrl), data)
        moved = jnp.max(jnp.abs(env.sim_state_of(data) - before))
        return valid & (moved <= tolerance), env.goal_from_data(data)

    return jax.jit(jax.vmap(settle_one))
