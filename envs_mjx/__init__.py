"""Goal-reaching environments for Skew-Fit: MJX scenes rendered to 48×48 inside jit, and
the point-mass corridor. Every env meets `envs_mjx.api.GoalEnvProtocol`.

    env = envs_mjx.make("door")                      # Visual Door, the paper's settings
    env = envs_mjx.make("pusher", episode_length=20)  # any field of the task's config
    envs_mjx.NAMES                                    # ("door", "pickup", "pointmass", "pusher")
"""

from __future__ import annotations

import contextlib
import io
import os

# MuJoCo's own renderer (envs_mjx.host) picks its OpenGL backend when mujoco is first imported:
# EGL works without a display (Mesa's llvmpipe on a CPU); MUJOCO_GL=osmesa is the other choice.
os.environ.setdefault("MUJOCO_GL", "egl")

# mujoco.mjx prints "Failed to import warp" (an optional GPU backend this project does not
# use) on stdout when first imported; import it once here, quietly.
with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx  # noqa: F401

NAMES: tuple[str, ...] = ("door", "pickup", "pointmass", "pusher")


def _classes(name: str):
    if name == "door":
        from envs_mjx.door import DoorConfig, DoorEnv
        return DoorEnv, DoorConfig
    if name == "pusher":
        from envs_mjx.pusher import PusherConfig, PusherEnv
        return PusherEnv, PusherConfig
    if name == "pickup":
        from envs_mjx.pickup import PickupConfig, PickupEnv
        return PickupEnv, PickupConfig
    if name == "pointmass":
        from envs_mjx.pointmass_env import PointMassConfig, PointMassEnv
        return PointMassEnv, PointMassConfig
    raise ValueError(f"env name={name!r} must be one of {NAMES}")


def make(name: str, goal_source=None, **config):
    """The environment `name` with its config's fields overridden by `config`."""
    env_class, config_class = _classes(name)
    return env_class(config_class(**config), goal_source)
