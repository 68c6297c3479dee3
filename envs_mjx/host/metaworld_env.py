"""Meta-World tasks (`pip install --no-deps metaworld==3.1.2`, docs/external_envs.md) as
Gymnasium goal envs, for `envs_mjx.host.gymnasium_env.GymnasiumGoalEnv`:

    GymnasiumGoalEnv("metaworld/door-open-v3", make_env=functools.partial(make_goal_env, "door-open-v3"),
                     goal_policy=scripted_goal_policy("door-open-v3"), success_threshold=0.08)

(`metaworld_goal_env` does exactly that.) A Meta-World task is not a goal-dict env: its
observation is one 39-vector [hand xyz, gripper, object xyz, object quaternion, a second
object's 7, the previous step's 18, the goal xyz]. `MetaWorldGoalDict` gives it the goal-dict
form: `observation` the vector, `achieved_goal` the object's position (door-open: the handle's
xyz, obs[4:7]), `desired_goal` the task's target (`_target_pos`, which the task sets at reset).

One fixed task (`metaworld.MT1(task, seed).train_tasks[0]`: door-open's door position and
target) and the task's own fixed camera `corner3` at the requested size. Evaluation goals are
reached states (no placer): episodes of the task's scripted policy (`metaworld.policies`,
door-open: `SawyerDoorOpenV3Policy`) with Gaussian action noise, which open the door to every
angle on the way; a random policy would hardly touch the handle.

Meta-World's step raises after `max_path_length` (500) steps since the last reset; the bridge
steps every env slot on one driver, so that count would be all slots' steps: it is lifted here
(the learner's episode length still ends every episode).
"""

from __future__ import annotations

import sys

import gymnasium
import numpy as np

INSTALL = "pip install --no-deps metaworld==3.1.2"
CAMERA_NAME = "corner3"
ACHIEVED = slice(4, 7)  # the object's xyz in Meta-World's 39-vector


def import_metaworld():
    """The metaworld module, or an ImportError saying how to install it beside MuJoCo 3.17."""
    try:
        import metaworld
    except ImportError as error:
        raise ImportError(f"--env metaworld needs Meta-World: {INSTALL} (its wheel pins mujoco==3.3.0; --no-deps "
                          f"keeps this project's MuJoCo, which runs it: docs/external_envs.md) ({error})") from None
    return metaworld


def goal_dict(task_env, vector: np.ndarray) -> dict:
    """Meta-World's observation [39] as Gymnasium's goal dict (module docstring)."""
    vector = np.asarray(vector, np.float64)
    return {"observation": vector, "achieved_goal": vector[ACHIEVED].copy(),
            "desired_goal": np.asarray(task_env._target_pos, np.float64).copy()}


def make_goal_env(task: str, render_mode: str = "rgb_array", width: int = 48, height: int = 48, seed: int = 0):
    """`MetaWorldGoalDict` over Meta-World task `task` (e.g. "door-open-v3"), its first MT1 task
    of `seed`, rendering from CAMERA_NAME at width x height."""
    metaworld = import_metaworld()
    try:
        benchmark = metaworld.MT1(task, seed=seed)
    except (KeyError, ValueError) as error:
        names = ", ".join(sorted(metaworld.env_dict.ALL_V3_ENVIRONMENTS))
        raise ValueError(f"--metaworld-task {task!r}: not a Meta-World v3 task ({error}); one of {names}") from None
    task_env = benchmark.train_classes[task](render_mode=render_mode, camera_name=CAMERA_NAME, width=width,
                                              height=height)
    task_env.set_task(benchmark.train_tasks[0])
    task_env.max_path_length = sys.maxsize  # module docstring
    return MetaWorldGoalDict(task_env, width, height)


class MetaWorldGoalDict(gymnasium.Wrapper):
    """A Meta-World task env with goal-dict observations (`goal_dict`), frames [height, width, 3]
    from a `mujoco.Renderer` of its model at CAMERA_NAME without shadows, reflections, skybox or
    multisampling: the task's own renderer draws them (3 shadow-casting lights, reflective
    floor, 68k mesh faces) in about 0.5 s a frame on a CPU's llvmpipe, this one in 20-40 ms.
    `GymnasiumGoalEnv(..., use_env_render=True)` takes its frames from `render()`."""

    def __init__(self, task_env, width: int, height: int):
        import mujoco

        super().__init__(task_env)
        model = task_env.unwrapped.model
        model.vis.quality.offsamples = 0
        self._renderer = mujoco.Renderer(model, height, width)
        vector = task_env.observation_space
        self.observation_space = gymnasium.spaces.Dict({
            "observation": vector,
            "achieved_goal": gymnasium.spaces.Box(-np.inf, np.inf, (3,), np.float64),
            "desired_goal": gymnasium.spaces.Box(-np.inf, np.inf, (3,), np.float64)})

    def reset(self, *, seed=None, options=None):
        vector, info = self.env.reset(seed=seed, options=options)
        return goal_dict(self.env.unwrapped, vector), info

    def step(self, action):
        vector, reward, terminated, truncated, info = self.env.step(action)
        return goal_dict(self.env.unwrapped, vector), reward, terminated, truncated, info

    def render(self) -> np.ndarray:
        """The frame [height, width, 3] uint8 of the current state (class docstring)."""
        import mujoco

        self._renderer.update_scene(self.env.unwrapped.data, camera=CAMERA_NAME)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
            self._renderer.scene.flags[flag] = 0
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()
        self.env.close()


def scripted_goal_policy(task: str, noise: float = 0.3):
    """fn(observation dict, rng) -> action [4] in [-1, 1]: task's scripted policy
    (`metaworld.policies`) plus N(0, noise²) per component, clipped."""
    import_metaworld()
    from metaworld import policies

    name = "Sawyer" + "".join(part.capitalize() for part in task.removesuffix("-v3").split("-")) + "V3Policy"
    if not hasattr(policies, name):
        raise ValueError(f"--metaworld-task {task!r}: metaworld.policies has no {name}")
    expert = getattr(policies, name)()

    def policy(observation: dict, rng: np.random.Generator) -> np.ndarray:
        action = np.asarray(expert.get_action(np.asarray(observation["observation"], np.float64)), np.float64)
        return np.clip(action + rng.normal(0.0, noise, action.shape), -1.0, 1.0)

    policy.__qualname__ = f"metaworld.policies.{name} + N(0, {noise}^2) action noise"
    return policy


def metaworld_goal_env(task: str, image_size: int = 48, success_threshold: float = 0.08, goal_episodes: int = 4,
                       goal_steps: int = 100, **options):
    """GymnasiumGoalEnv of Meta-World task `task` (module docstring); success as Meta-World's
    8 cm (door-open measures only the handle's x; here the 3-d distance). Goal collection: 4
    scripted episodes of 100 steps (door-open's policy has the door open by step ~100)."""
    import functools

    from envs_mjx.host.gymnasium_env import GymnasiumGoalEnv

    return GymnasiumGoalEnv(f"metaworld/{task}", image_size=image_size, success_threshold=success_threshold,
                            make_env=functools.partial(make_goal_env, task), goal_set="reached", use_env_render=True,
                            goal_policy=scripted_goal_policy(task), goal_episodes=goal_episodes,
                            goal_steps=goal_steps, **options)
