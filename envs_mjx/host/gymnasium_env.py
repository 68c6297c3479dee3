"""`GymnasiumGoalEnv`: a Gymnasium goal-conditioned env (observations a dict of `observation`,
`achieved_goal`, `desired_goal`; rendering `render_mode="rgb_array"`) as a `HostEnv`.

    GymnasiumGoalEnv("FetchPush-v4")        # Gymnasium-Robotics (pip install gymnasium-robotics)

What the learner sees and what is measured:
- frames: the env's own renders at `image_size`² from `camera` (a MuJoCo free camera;
  FETCH_CAMERA looks down at the table), with every MuJoCo site hidden (sites are markers:
  Fetch draws its own goal as one, which would show the env's goal in every frame);
- sim_state: `achieved_goal` (FetchPush: the object's xyz); metrics `goal_distance` =
  ‖achieved − goal‖ and `success` (below `success_threshold`, Fetch's 0.05 m);
- goal frames (`goals`): the env's own goal sampler (`_sample_goal`), each goal put into the
  scene by `place_goal` (Fetch: the object moved to the goal) and rendered.
Every reset uses `reset_seed`, so a new episode starts where the first did (the learner picks
its own goals; the env's goal is never used). MuJoCo-based envs are settable: the physics
state with the solver's warm start (`mj_getState`) makes a run replayable and --resume exact.

Gymnasium-Robotics 1.4.2 compares MuJoCo 3.17's joint-type enums with numpy integers in
`utils.mujoco_utils` and fails an assertion for every Fetch env; `patch_gymnasium_robotics`
puts in joint helpers that compare integers (the same functions otherwise).
"""

from __future__ import annotations

import numpy as np

from envs_mjx.host.interface import Observation

FETCH_CAMERA = {"distance": 1.1, "azimuth": 180.0, "elevation": -55.0, "lookat": np.array([1.3, 0.75, 0.42])}
JOINT_WIDTHS = {0: (7, 6), 1: (4, 3), 2: (1, 1), 3: (1, 1)}  # mjtJoint free, ball, slide, hinge: (qpos, qvel)


def patch_gymnasium_robotics() -> None:
    """Joint helpers of `gymnasium_robotics.utils.mujoco_utils` that compare joint types as ints."""
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    def joint_slice(model, name, velocity):
        joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if joint_id == -1:
            raise ValueError(f"joint {name!r} is not part of the model")
        width = JOINT_WIDTHS[int(model.jnt_type[joint_id])][int(velocity)]
        start = int(model.jnt_dofadr[joint_id] if velocity else model.jnt_qposadr[joint_id])
        return slice(start, start + width)

    def setter(velocity):
        def set_joint(model, data, name, value):
            rows = joint_slice(model, name, velocity)
            target = data.qvel if velocity else data.qpos
            target[rows] = np.asarray(value).reshape(-1) if rows.stop - rows.start > 1 else value
        return set_joint

    def getter(velocity):
        def get_joint(model, data, name):
            return (data.qvel if velocity else data.qpos)[joint_slice(model, name, velocity)].copy()
        return get_joint

    mujoco_utils.set_joint_qpos, mujoco_utils.set_joint_qvel = setter(False), setter(True)
    mujoco_utils.get_joint_qpos, mujoco_utils.get_joint_qvel = getter(False), getter(True)


def place_fetch_object(env, goal: np.ndarray) -> None:
    """Fetch: the object (joint `object0:joint`) at the goal position, at rest."""
    from gymnasium_robotics.utils import mujoco_utils

    qpos = mujoco_utils.get_joint_qpos(env.model, env.data, "object0:joint")
    qpos[:3] = goal
    mujoco_utils.set_joint_qpos(env.model, env.data, "object0:joint", qpos)
    mujoco_utils.set_joint_qvel(env.model, env.data, "object0:joint", np.zeros(6))


GOAL_PLACERS = {"Fetch": place_fetch_object}  # env id prefix -> place_goal(env, goal)


class GymnasiumGoalEnv:
    """`HostEnv` over `gymnasium.make(env_id, render_mode="rgb_array", ...)` (module docstring)."""

    observation_dtype = np.uint8
    metric_names = ("goal_distance", "success")
    reset_free = False
    control_period_s = None

    def __init__(self, env_id: str, image_size: int = 48, camera: dict | None = None, success_threshold: float = 0.05,
                 reset_seed: int = 0, make_options: dict | None = None, place_goal=None):
        import gymnasium

        if env_id.startswith("Fetch"):
            import gymnasium_robotics

            gymnasium.register_envs(gymnasium_robotics)
            patch_gymnasium_robotics()
            camera = FETCH_CAMERA if camera is None else camera
        self.env_id = env_id
        options = dict(make_options or {})
        if camera is not None:
            options["default_camera_config"] = camera
        try:
            wrapped = gymnasium.make(env_id, render_mode="rgb_array", width=image_size, height=image_size, **options)
        except gymnasium.error.Error as error:
            raise ValueError(f"gymnasium.make({env_id!r}): {error}") from None
        self.env = wrapped.unwrapped
        if place_goal is None:
            place_goal = next((placer for prefix, placer in GOAL_PLACERS.items() if env_id.startswith(prefix)), None)
        self.place_goal = place_goal
        self.success_threshold, self.reset_seed = float(success_threshold), int(reset_seed)
        first, _ = self.env.reset(seed=self.reset_seed)
        for key in ("observation", "achieved_goal", "desired_goal"):
            if not isinstance(first, dict) or key not in first:
                raise ValueError(f"{env_id}: observations must be a dict with 'observation', 'achieved_goal' and "
                                 f"'desired_goal' (Gymnasium's goal-env convention); got {type(first).__name__}")
        self.sim_state_size = int(np.asarray(first["achieved_goal"]).size)
        self.action_size = int(np.prod(self.env.action_space.shape))
        self._action_low, self._action_high = self.env.action_space.low, self.env.action_space.high
        self._mujoco = hasattr(self.env, "model") and hasattr(self.env, "data")
        if self._mujoco:
            import mujoco

            self.env.model.site_rgba[:, 3] = 0.0  # sites are markers (Fetch's goal): not drawn
            self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
            self._state_size = mujoco.mj_stateSize(self.env.model, self._state_spec)
        else:
            self.get_state = self.set_state = None
        frame = self._render()
        self.observation_shape = frame.shape
        self._achieved = np.asarray(first["achieved_goal"], np.float32).reshape(-1)

    # ----- HostEnv ----------------------------------------------------------------------
    def reset(self) -> Observation:
        observation, _ = self.env.reset(seed=self.reset_seed)
        return self._observe(observation)

    def begin_episode(self) -> Observation:
        return self.reset()

    def step(self, action: np.ndarray) -> Observation:
        low, high = self._action_low, self._action_high
        action = low + (np.clip(np.asarray(action, np.float64), -1.0, 1.0) + 1.0) * 0.5 * (high - low)
        observation, *_ = self.env.step(action.astype(self.env.action_space.dtype))
        return self._observe(observation)

    def metrics(self, sim_state, goal_sim_state) -> dict[str, float]:
        distance = float(np.linalg.norm(np.asarray(sim_state) - np.asarray(goal_sim_state)))
        return {"goal_distance": distance, "success": float(distance < self.success_threshold)}

    def goals(self, num_goals: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        if self.place_goal is None:
            raise ValueError(f"{self.env_id}: no way to put a goal into the scene for its image; pass "
                             f"GymnasiumGoalEnv(place_goal=fn(env, goal)) (known: {', '.join(GOAL_PLACERS)})")
        saved = self.get_state() if self._mujoco else None
        self.env.reset(seed=self.reset_seed)
        start = self.get_state() if self._mujoco else None
        self.env.np_random = np.random.default_rng(seed)  # the env's goal sampler draws from it
        states, frames = [], []
        for _ in range(num_goals):
            if start is not None:
                self.set_state(start)
            goal = np.asarray(self.env._sample_goal(), np.float64)
            self.place_goal(self.env, goal)
            self._forward()
            observation = self.env._get_obs()
            states.append(np.asarray(observation["achieved_goal"], np.float32).reshape(-1))
            frames.append(self._render())
        if saved is not None:
            self.set_state(saved)
        return np.stack(states), np.stack(frames)

    def close(self) -> None:
        self.env.close()

    def get_state(self) -> np.ndarray:
        import mujoco

        state = np.empty(self._state_size, np.float64)
        mujoco.mj_getState(self.env.model, self.env.data, state, self._state_spec)
        return state

    def set_state(self, state: np.ndarray) -> None:
        import mujoco

        mujoco.mj_setState(self.env.model, self.env.data, np.asarray(state, np.float64), self._state_spec)
        self._forward()

    # ----- parts --------------------------------------------------------------------------
    def _forward(self) -> None:
        if self._mujoco:
            import mujoco

            mujoco.mj_forward(self.env.model, self.env.data)

    def _render(self) -> np.ndarray:
        return np.ascontiguousarray(self.env.mujoco_renderer.render("rgb_array") if self._mujoco
                                    else self.env.render(), np.uint8)

    def _observe(self, observation) -> Observation:
        return Observation(frame=self._render(),
                           sim_state=np.asarray(observation["achieved_goal"], np.float32).reshape(-1))
