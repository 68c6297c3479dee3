"""What an environment outside JAX implements: `HostEnv` (a robot's driver, MuJoCo's C
simulator, a Gymnasium env), numpy in and numpy out.

The learner never calls it directly: `envs_mjx.host.bridge.HostGoalEnv` turns it into a
`GoalEnvProtocol` env whose reset, step and episode start call back into Python from the
jitted program, so exploration, evaluation, videos and `experiments.evaluate` run on it
unchanged and every phase that does not touch the env (SAC, VAE, latent refresh, density
pass, skew weights) is the same jitted code as for the MJX tasks.

Shapes (one env):
    Observation.frame      [*O]: what the learner sees, e.g. [48, 48, 3] uint8 camera image
    Observation.sim_state  [S] float32: the true state (for metrics only; the learner never
                           reads it: a robot reports e.g. hand xyz and door angle from its
                           encoders or a tracker)
    action                 [A] float32 in [-1, 1]

A driver author implements the methods below (`HostEnv`). Two optional methods make the env a
pure function of an array state, which the bridge then keeps in the learner's carry:

    get_state() -> [K] float64     everything that decides the env's future (a simulator's
    set_state(state [K] float64)   qpos, qvel, act, ctrl, ...)

With them a run resumes bit-identically and an evaluation can be repeated exactly (videos,
`experiments.evaluate`). Without them (a robot) the bridge keeps one driver per env slot,
the env continues from wherever it is on --resume, and a repeated evaluation runs new
episodes on it.

A driver may also keep `last_goals`, a dict saying how its latest `goals` call made them (a
collection's seeds and counts); the bridge records it with each goal set (`HostGoalEnv.
goal_records`, in summary.json's notes for `experiments.external`).

Failures. A driver raises `FrameDropped` when a step's frame did not arrive (the fixed-rate
loop, `envs_mjx.host.control_loop.FixedRateLoop`, holds the previous frame and counts it) and
any other exception for a fault it cannot recover from: the run then stops with the
driver's message and where its newest checkpoint is (`--resume DIR` continues from there).
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np


@dataclasses.dataclass(frozen=True)
class Observation:
    """What the env shows after a reset or a step (shapes in the module docstring)."""

    frame: np.ndarray
    sim_state: np.ndarray


class FrameDropped(RuntimeError):
    """The step ran but its frame did not arrive (a camera timeout, a corrupt frame)."""


@runtime_checkable
class HostEnv(Protocol):
    """The interface of an env that steps outside JAX (module docstring)."""

    observation_shape: tuple[int, ...]  # [*O], e.g. (48, 48, 3)
    observation_dtype: np.dtype  # np.uint8 for images
    action_size: int  # A
    sim_state_size: int  # S
    metric_names: tuple[str, ...]  # the keys `metrics` returns, in order; the first is the task's distance
    reset_free: bool  # True: a new episode keeps the env as it is (the paper's Door)
    control_period_s: float | None  # seconds per step on real hardware (None: a simulator, as fast as it goes)

    def reset(self) -> Observation:
        """The env at its start state (a fresh simulator; a robot homes itself)."""

    def begin_episode(self) -> Observation:
        """A new episode: a reset-free env stays as it is, any other one resets."""

    def step(self, action: np.ndarray) -> Observation:
        """Apply action [A] for one control period; may raise `FrameDropped`."""

    def metrics(self, sim_state: np.ndarray, goal_sim_state: np.ndarray) -> dict[str, float]:
        """The task's metrics of a true state against a goal's (keys `metric_names`)."""

    def goals(self, num_goals: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Goal states [G, S] float32 and their frames [G, *O] (a simulator renders them; a
        robot returns recorded goal images with the states they were taken at)."""

    def close(self) -> None:
        """Release the hardware or renderer."""


def is_settable(env) -> bool:
    """Whether env has `get_state` / `set_state` (module docstring)."""
    return callable(getattr(env, "get_state", None)) and callable(getattr(env, "set_state", None))


def check_observation(env: HostEnv, observation: Observation, where: str) -> Observation:
    """observation with its arrays as the env declared them, or a ValueError that names the field."""
    if not isinstance(observation, Observation):
        raise ValueError(f"{type(env).__name__}.{where} returned {type(observation).__name__}, need an Observation")
    frame = np.asarray(observation.frame)
    if frame.shape != tuple(env.observation_shape) or frame.dtype != np.dtype(env.observation_dtype):
        raise ValueError(f"{type(env).__name__}.{where}: Observation.frame is {frame.shape} {frame.dtype}, declared "
                         f"{tuple(env.observation_shape)} {np.dtype(env.observation_dtype)}")
    sim_state = np.asarray(observation.sim_state, np.float32)
    if sim_state.shape != (env.sim_state_size,):
        raise ValueError(f"{type(env).__name__}.{where}: Observation.sim_state has shape {sim_state.shape}, declared "
                         f"({env.sim_state_size},)")
    return Observation(frame=frame, sim_state=sim_state)
