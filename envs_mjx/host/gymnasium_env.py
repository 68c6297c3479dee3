"""`GymnasiumGoalEnv`: a Gymnasium goal-conditioned env (observations a dict of `observation`,
`achieved_goal`, `desired_goal`; rendering `render_mode="rgb_array"`) as a `HostEnv`.

    GymnasiumGoalEnv("FetchPush-v4")        # Gymnasium-Robotics (pip install gymnasium-robotics)
    GymnasiumGoalEnv("FetchReach-v4")       # no object to place: goals are reached states
    GymnasiumGoalEnv("PointMaze_UMaze-v3")  # MuJoCo inside a wrapper env (PointMazeEnv.point_env)

What the learner sees and what is measured:
- frames: the env's own renders at `image_size`² from `camera` (a MuJoCo free camera;
  CAMERAS by family: FETCH_CAMERA looks down at the table, FetchReach's from farther, PointMaze's
  straight down), with the sites that mark the env's own goal hidden (`hide_goal_sites`: Fetch
  draws its goal as site `target0`, which would show the env's goal in every frame);
- sim_state: `achieved_goal` (FetchPush: the object's xyz); metrics `goal_distance` =
  ‖achieved − goal‖ and `success` (below `success_threshold`: the family's own, Fetch's
  0.05 m, PointMaze's 0.45 m);
- goal frames (`goals`), two ways (`goal_set`):
  "placed": the env's own goal sampler (`_sample_goal`), each goal put into the scene by a
    placer (`place_goal`; known: PLACERS, the Fetch object) and rendered;
  "reached": states the env reaches. `goal_episodes` episodes of `goal_steps` steps, each from
    `reset(seed=s)` with its own seed s (so they cover the env's reset distribution), under
    `goal_policy` (default: uniform random actions), recording every visited state's frame
    and `achieved_goal`; the goals are a farthest-point subset over `achieved_goal`
    (`farthest_point_indices`). The whole collection is a function of `goals`' seed, and
    `last_goals` records it (seeds, counts, policy) for summary.json.
  The default is "placed" where a placer is known for the env, else "reached".
Every training reset uses `reset_seed`, so a new episode starts where the first did (the
learner picks its own goals; the env's goal is never used).

MuJoCo parts. The model, data and renderer are looked for in the env and in the envs it holds
(`find_mujoco_parts`: a wrapper's `.env`, PointMaze's `point_env`, ...). With a model and data
the env is settable: the physics state with the solver's warm start (`mj_getState`) makes a run
replayable and --resume exact. Frames come from the renderer found (`mujoco_renderer`), or from
`env.render()` where none is (`render_path` says which).

Rejected at construction, one line naming what is missing: observations that are not the goal
dict, no rgb_array rendering, frames of another size than `image_size`², frames that do not
change when the env moves (`FRAME_CHECK_STEPS` random steps), goal_set="placed" without a
placer. A goal set whose images are all alike is refused when it is made (at construction
for the bridge's goal pool).

Gymnasium-Robotics 1.4.2 compares MuJoCo 3.17's joint-type enums with numpy integers in
`utils.mujoco_utils` and fails an assertion for every Fetch env; `patch_gymnasium_robotics`
puts in joint helpers that compare integers (the same functions otherwise).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable

import numpy as np

from envs_mjx.host.interface import Observation

FETCH_CAMERA = {"distance": 1.1, "azimuth": 180.0, "elevation": -55.0, "lookat": np.array([1.3, 0.75, 0.42])}
# FetchReach's reached states take the gripper off the table and up to 0.8 m: FETCH_CAMERA
# loses it in about a third of them, this one shows the whole arm in every one.
FETCH_REACH_CAMERA = {"distance": 1.9, "azimuth": 180.0, "elevation": -40.0, "lookat": np.array([1.3, 0.75, 0.55])}
JOINT_WIDTHS = {0: (7, 6), 1: (4, 3), 2: (1, 1), 3: (1, 1)}  # mjtJoint free, ball, slide, hinge: (qpos, qvel)
GOAL_SETS = ("reached", "placed")
FRAME_CHECK_STEPS = 10  # random steps at construction; frames that never change are refused
GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")
GOAL_SITE_WORDS = ("target", "goal")  # sites named so mark the env's own goal: hidden
SUCCESS_THRESHOLDS = {"Fetch": 0.05, "PointMaze": 0.45, "AntMaze": 0.45}  # id prefix -> the family's own (m)
DEFAULT_SUCCESS_THRESHOLD = 0.05  # any other env, unless success_threshold says

GoalPolicy = Callable[[dict, np.random.Generator], np.ndarray]  # (observation dict, rng) -> action [A] in [-1, 1]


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


@dataclasses.dataclass(frozen=True)
class Placer:
    """Puts a goal into the scene of envs whose id starts with `prefix` and whose model has `joint`."""

    prefix: str
    joint: str
    place: Callable  # place(env, goal [S]) -> None

    def describe(self) -> str:
        return f"{self.prefix}* envs with joint {self.joint!r}"


PLACERS = (Placer("Fetch", "object0:joint", place_fetch_object),)  # FetchPush, FetchSlide, FetchPickAndPlace


def known_placer(env_id: str, model) -> Placer | None:
    """The placer of PLACERS for env_id whose joint the model has (model None: no MuJoCo, none)."""
    if model is None:
        return None
    import mujoco

    for placer in PLACERS:
        if env_id.startswith(placer.prefix) and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, placer.joint) != -1:
            return placer
    return None


@dataclasses.dataclass(frozen=True)
class MujocoParts:
    """What `find_mujoco_parts` found: model and data (None: not a MuJoCo env), the renderer
    (gymnasium's MujocoRenderer of that model; None: frames from env.render()), and where."""

    model: object
    data: object
    renderer: object
    where: str


def _held_envs(obj, path: str):
    """(path, value) of the envs obj holds: a wrapper's `.env`, and attributes that are envs."""
    import gymnasium

    held = []
    inner = getattr(obj, "env", None) if isinstance(obj, gymnasium.Wrapper) else None
    if inner is not None:
        held.append((f"{path}.env", inner))
    for name, value in getattr(obj, "__dict__", {}).items():
        if isinstance(value, gymnasium.Env) and value is not inner:
            held.append((f"{path}.{name}", value))
    return held


def find_mujoco_parts(env, max_depth: int = 4) -> MujocoParts:
    """The MuJoCo model, data and renderer of env, looked for breadth-first in env and the envs
    it holds (`_held_envs`, up to max_depth levels): the first object with an MjModel `model`
    and MjData `data`, and the first `mujoco_renderer` that draws that model."""
    import mujoco

    model = data = renderer = None
    where, level, seen = "env", [("env", env)], set()
    for _ in range(max_depth + 1):
        following = []
        for path, obj in level:
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            if model is None and isinstance(getattr(obj, "model", None), mujoco.MjModel) \
                    and isinstance(getattr(obj, "data", None), mujoco.MjData):
                model, data, where = obj.model, obj.data, path
            candidate = getattr(obj, "__dict__", {}).get("mujoco_renderer")  # MujocoEnv sets it in __init__
            if renderer is None and candidate is not None and getattr(candidate, "model", None) is not None:
                renderer = (path, candidate)
            following.extend(_held_envs(obj, path))
        level = following
    if renderer is not None and (model is None or renderer[1].model is not model):
        # a renderer of another model than the env's does not show its state: frames from env.render()
        return MujocoParts(model=model, data=data, renderer=None,
                           where=f"{where}; {renderer[0]}.mujoco_renderer draws another model, not used")
    return MujocoParts(model=model, data=data, renderer=None if renderer is None else renderer[1],
                       where=where if renderer is None else f"{where}; renderer {renderer[0]}.mujoco_renderer")


def farthest_point_indices(points: np.ndarray, count: int) -> np.ndarray:
    """[count] int indices into points [N, D]: first the point farthest from the points' mean,
    then each time the point farthest from those already picked (ties: the lowest index).
    ValueError when count is outside [1, N] or fewer than count points are distinct."""
    points = np.asarray(points, np.float64).reshape(len(points), -1)
    if not 1 <= count <= len(points):
        raise ValueError(f"count={count}: need 1 <= count <= {len(points)} (the candidate points)")
    picked = [int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
    nearest = np.linalg.norm(points - points[picked[0]], axis=1)
    for _ in range(count - 1):
        index = int(np.argmax(nearest))
        if nearest[index] == 0.0:
            raise ValueError(f"only {len(picked)} distinct points among {len(points)}; need {count}")
        picked.append(index)
        nearest = np.minimum(nearest, np.linalg.norm(points - points[index], axis=1))
    return np.asarray(picked)


def hide_goal_sites(model) -> tuple[str, ...]:
    """Makes the sites whose names hold a GOAL_SITE_WORDS word transparent (markers of the env's own
    goal, e.g. Fetch's `target0`, PointMaze's `target`); their names. Other sites stay (PointMaze
    draws its ball as `particle_site`)."""
    import mujoco

    hidden = []
    for index in range(model.nsite):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, index) or ""
        if any(word in name.lower() for word in GOAL_SITE_WORDS):
            model.site_rgba[index, 3] = 0.0
            hidden.append(name)
    return tuple(hidden)


def point_maze_camera(env) -> dict:
    """Straight down at the maze's centre, its whole width in view (PointMaze's and AntMaze's
    own cameras look from the side and show the agent in few of its states)."""
    maze = env.maze
    extent = max(maze.map_length, maze.map_width) * maze.maze_size_scaling
    return {"distance": float(extent), "elevation": -90.0, "azimuth": 90.0, "lookat": np.zeros(3)}


CAMERAS = {"FetchReach": FETCH_REACH_CAMERA, "Fetch": FETCH_CAMERA,  # id prefix (the first that matches) ->
           "PointMaze": point_maze_camera, "AntMaze": point_maze_camera}  # camera, or fn(env) -> camera


def default_camera(env_id: str, env) -> dict | None:
    """The camera of CAMERAS for env_id's family (None: the env's own)."""
    for prefix, camera in CAMERAS.items():
        if env_id.startswith(prefix):
            return camera(env) if callable(camera) else camera
    return None


def apply_camera(renderer, camera: dict) -> None:
    """camera (MuJoCo free-camera attributes) as the renderer's, also on a viewer it already made."""
    renderer.default_cam_config = dict(camera)
    if getattr(renderer, "viewer", None) is not None:
        renderer._set_cam_config()


def render_current(renderer) -> np.ndarray:
    """renderer's rgb_array frame [H, W, 3], its OpenGL context made current first: another env's
    renderer made or freed since (a closed or collected env) leaves its own current or none, and
    the frame would silently be a stale one."""
    renderer._get_viewer("rgb_array").make_context_current()
    return renderer.render("rgb_array")


def random_policy(observation: dict, rng: np.random.Generator, action_size: int) -> np.ndarray:
    """Uniform actions [action_size] in [-1, 1] (the default goal-collection policy)."""
    del observation
    return rng.uniform(-1.0, 1.0, action_size)


def check_goal_dict(env_id: str, observation) -> None:
    """ValueError unless observation is Gymnasium's goal dict (GOAL_KEYS)."""
    if not isinstance(observation, dict):
        raise ValueError(f"{env_id}: observations are {type(observation).__name__}, need a dict with "
                         f"{', '.join(map(repr, GOAL_KEYS))} (Gymnasium's goal-env convention)")
    missing = [key for key in GOAL_KEYS if key not in observation]
    if missing:
        raise ValueError(f"{env_id}: the observation dict lacks {', '.join(map(repr, missing))} (has "
                         f"{', '.join(map(repr, observation))}; Gymnasium's goal-env convention)")


def check_rgb_array(env_id: str, env) -> None:
    """ValueError unless env declares render_mode 'rgb_array' in its metadata and renders with it."""
    modes = list((getattr(env, "metadata", None) or {}).get("render_modes", []))
    if "rgb_array" not in modes:
        raise ValueError(f"{env_id}: no rgb_array rendering (metadata render_modes {modes}); frames are what the "
                         f"learner sees")
    if getattr(env, "render_mode", None) != "rgb_array":
        raise ValueError(f"{env_id}: render_mode is {getattr(env, 'render_mode', None)!r}, need 'rgb_array'")


def check_frame(env_id: str, frame, image_size: int) -> np.ndarray:
    """frame as [image_size, image_size, 3] uint8, or a ValueError naming what it is."""
    if frame is None:
        raise ValueError(f"{env_id}: render() returned None, need an rgb_array frame")
    frame = np.asarray(frame)
    if frame.shape != (image_size, image_size, 3) or frame.dtype != np.uint8:
        raise ValueError(f"{env_id}: frames are {frame.shape} {frame.dtype}, need ({image_size}, {image_size}, 3) "
                         f"uint8 (image_size; the env's width/height arguments)")
    return np.ascontiguousarray(frame)


def check_frames_move(env_id: str, frames: np.ndarray, observations: np.ndarray) -> None:
    """ValueError when frames [T+1, *O] are all the first (the env's observations [T+1, N] say
    whether the env moved at all)."""
    if np.any(frames != frames[:1]):
        return
    moved = bool(np.any(observations != observations[:1]))
    raise ValueError(f"{env_id}: the frames did not change over {len(frames) - 1} random steps"
                     + (" while its observation did: the camera does not show what moves (pass camera=...)"
                        if moved else " (nor did its observation: the actions move nothing)"))


class GymnasiumGoalEnv:
    """`HostEnv` over `gymnasium.make(env_id, render_mode="rgb_array", ...)` (module docstring).

    camera: MuJoCo free-camera attributes (None: CAMERAS for the env's family, else its own).
    success_threshold: metres (None: SUCCESS_THRESHOLDS for the env's family, else 0.05).
    goal_set: "reached", "placed" or None (placed where a placer is known). goal_policy:
    `fn(observation dict, rng) -> action [A] in [-1, 1]` for reached goals (None: uniform random
    actions, each held goal_action_hold steps); goal_episodes x goal_steps: the collection.
    make_env: instead of gymnasium.make, `make_env(render_mode=, width=, height=,
    **make_options)` -> the env to step (stepped as it is, not `.unwrapped`). use_env_render:
    frames from env.render() even where a mujoco_renderer is found (an env that draws its own)."""

    observation_dtype = np.uint8
    metric_names = ("goal_distance", "success")
    reset_free = False
    control_period_s = None

    def __init__(self, env_id: str, image_size: int = 48, camera: dict | None = None,
                 success_threshold: float | None = None,
                 reset_seed: int = 0, make_options: dict | None = None, place_goal=None, goal_set: str | None = None,
                 goal_policy: GoalPolicy | None = None, goal_episodes: int = 8, goal_steps: int = 50,
                 goal_action_hold: int = 5, make_env: Callable | None = None, use_env_render: bool = False):
        if goal_set is not None and goal_set not in GOAL_SETS:
            raise ValueError(f"goal_set={goal_set!r}: one of {', '.join(GOAL_SETS)} (or None: placed where known)")
        for name, value in (("goal_episodes", goal_episodes), ("goal_steps", goal_steps),
                            ("goal_action_hold", goal_action_hold), ("image_size", image_size)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}={value!r}: need an int >= 1")
        self.env_id, self.image_size = env_id, int(image_size)
        self.env = self._make(env_id, image_size, make_options, make_env)
        check_rgb_array(env_id, self.env)
        if success_threshold is None:
            success_threshold = next((value for prefix, value in SUCCESS_THRESHOLDS.items()
                                      if env_id.startswith(prefix)), DEFAULT_SUCCESS_THRESHOLD)
        self.success_threshold, self.reset_seed = float(success_threshold), int(reset_seed)
        first, _ = self.env.reset(seed=self.reset_seed)
        check_goal_dict(env_id, first)
        self.sim_state_size = int(np.asarray(first["achieved_goal"]).size)
        self.action_size = int(np.prod(self.env.action_space.shape))
        self._action_low, self._action_high = self.env.action_space.low, self.env.action_space.high
        self.parts = find_mujoco_parts(self.env)
        if use_env_render:
            self.parts = dataclasses.replace(self.parts, renderer=None, where=f"{self.parts.where}; frames env.render()")
        self._mujoco = self.parts.model is not None
        self.render_path = "mujoco_renderer" if self.parts.renderer is not None else "env.render()"
        if self._mujoco:
            import mujoco

            self.hidden_sites = hide_goal_sites(self.parts.model)
            self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
            self._state_size = mujoco.mj_stateSize(self.parts.model, self._state_spec)
        else:
            self.get_state = self.set_state = None
            self.hidden_sites = ()
        self.camera = default_camera(env_id, self.env) if camera is None else camera
        if self.camera is not None:
            if self.parts.renderer is None:
                raise ValueError(f"{env_id}: camera={self.camera} needs the env's mujoco_renderer; it renders through "
                                 f"env.render() (found: {self.parts.where})")
            apply_camera(self.parts.renderer, self.camera)
        self.observation_shape = self._render().shape
        self._check_frames_move()
        self.env.reset(seed=self.reset_seed)
        placer = known_placer(env_id, self.parts.model)
        if place_goal is None and placer is not None:
            place_goal = placer.place
        if goal_set == "placed" and place_goal is None:
            known = "; ".join(p.describe() for p in PLACERS)
            raise ValueError(f"{env_id}: goal_set='placed' needs a placer to put a goal into the scene (known: "
                             f"{known}; or pass place_goal=fn(env, goal)); use goal_set='reached'")
        self.place_goal = place_goal
        self.goal_set = goal_set or ("placed" if place_goal is not None else "reached")
        missing = [name for name in ("_sample_goal", "_get_obs") if not callable(getattr(self.env, name, None))]
        if self.goal_set == "placed" and missing:
            raise ValueError(f"{env_id}: goal_set='placed' samples goals with the env's _sample_goal and reads them "
                             f"with _get_obs; it lacks {', '.join(missing)}: use goal_set='reached'")
        self.goal_policy = goal_policy
        self.goal_episodes, self.goal_steps, self.goal_action_hold = int(goal_episodes), int(goal_steps), \
            int(goal_action_hold)
        self.last_goals: dict | None = None

    # ----- HostEnv ----------------------------------------------------------------------
    def reset(self) -> Observation:
        observation, _ = self.env.reset(seed=self.reset_seed)
        return self._observe(observation)

    def begin_episode(self) -> Observation:
        return self.reset()

    def step(self, action: np.ndarray) -> Observation:
        return self._observe(self._step(action))

    def metrics(self, sim_state, goal_sim_state) -> dict[str, float]:
        distance = float(np.linalg.norm(np.asarray(sim_state) - np.asarray(goal_sim_state)))
        return {"goal_distance": distance, "success": float(distance < self.success_threshold)}

    def goals(self, num_goals: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Goal states [G, S] float32 and frames [G, *O] of `goal_set` (module docstring);
        the env's state is as before. `last_goals` records how they were made."""
        saved = self.get_state() if self._mujoco else None
        if self.goal_set == "placed":
            states, frames, record = self._placed_goals(num_goals, seed)
        else:
            states, frames, record = self._reached_goals(num_goals, seed)
        if saved is not None:
            self.set_state(saved)
        if num_goals > 1 and np.all(frames == frames[:1]):
            raise ValueError(f"{self.env_id}: the {num_goals} {self.goal_set} goal images are all alike (their "
                             f"achieved_goals are not): the camera does not show where the goals differ")
        self.last_goals = {"goal_set": self.goal_set, "num_goals": int(num_goals), "seed": int(seed), **record}
        return states, frames

    def close(self) -> None:
        self.env.close()

    def get_state(self) -> np.ndarray:
        import mujoco

        state = np.empty(self._state_size, np.float64)
        mujoco.mj_getState(self.parts.model, self.parts.data, state, self._state_spec)
        return state

    def set_state(self, state: np.ndarray) -> None:
        import mujoco

        mujoco.mj_setState(self.parts.model, self.parts.data, np.asarray(state, np.float64), self._state_spec)
        self._forward()

    # ----- goal sets ----------------------------------------------------------------------
    def _placed_goals(self, num_goals: int, seed: int):
        """The env's goal sampler, each goal placed and rendered from the reset state."""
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
        record = {"sampler": "env._sample_goal with np_random = default_rng(seed)",
                  "placer": getattr(self.place_goal, "__qualname__", repr(self.place_goal)),
                  "start": f"reset(seed={self.reset_seed})"}
        return np.stack(states), np.stack(frames), record

    def _reached_goals(self, num_goals: int, seed: int):
        """Visited states of goal_episodes episodes (reset seeds and actions from seed), the
        farthest-point subset over achieved_goal."""
        rng = np.random.default_rng(seed)
        reset_seeds = [int(s) for s in rng.integers(0, 2**31 - 1, self.goal_episodes)]
        achieved, frames = [], []
        for reset_seed in reset_seeds:
            observation, _ = self.env.reset(seed=reset_seed)
            for t in range(self.goal_steps + 1):
                if t > 0:
                    if self.goal_policy is not None:
                        action = np.asarray(self.goal_policy(observation, rng), np.float64)
                    elif (t - 1) % self.goal_action_hold == 0:  # a random action held goal_action_hold steps
                        action = random_policy(observation, rng, self.action_size)
                    if action.shape != (self.action_size,):
                        raise ValueError(f"goal_policy returned an action of shape {action.shape}, need "
                                         f"({self.action_size},)")
                    observation = self._step(action)
                achieved.append(np.asarray(observation["achieved_goal"], np.float32).reshape(-1))
                frames.append(self._render())
        achieved = np.stack(achieved)
        try:
            chosen = farthest_point_indices(achieved, num_goals)
        except ValueError as error:
            raise ValueError(f"{self.env_id}: reached goals from the visited states' achieved_goals: {error}; "
                             f"raise goal_episodes ({self.goal_episodes}) or goal_steps ({self.goal_steps})") from None
        policy = f"uniform random actions in [-1, 1], each held {self.goal_action_hold} steps" \
            if self.goal_policy is None else \
            getattr(self.goal_policy, "__qualname__", repr(self.goal_policy))
        record = {"episodes": self.goal_episodes, "steps_per_episode": self.goal_steps, "reset_seeds": reset_seeds,
                  "policy": policy, "policy_rng": "default_rng(seed), after the reset seeds",
                  "candidates": int(len(achieved)),
                  "selection": "farthest-point over achieved_goal, from the one farthest from their mean"}
        return achieved[chosen], np.stack(frames)[chosen], record

    # ----- parts --------------------------------------------------------------------------
    @staticmethod
    def _make(env_id, image_size, make_options, make_env):
        """The env to step: make_env(...) as it is, or gymnasium.make(env_id, ...).unwrapped."""
        import gymnasium

        if make_env is None and env_id not in gymnasium.registry:
            try:  # Gymnasium-Robotics' ids (Fetch, PointMaze, ...) are registered when it is imported
                import gymnasium_robotics
            except ImportError:
                pass  # gymnasium.make names the unknown id
            else:
                gymnasium.register_envs(gymnasium_robotics)
        if "gymnasium_robotics" in sys.modules:
            patch_gymnasium_robotics()
        kwargs = dict(render_mode="rgb_array", width=image_size, height=image_size, **dict(make_options or {}))
        try:
            return make_env(**kwargs) if make_env is not None else gymnasium.make(env_id, **kwargs).unwrapped
        except gymnasium.error.Error as error:
            raise ValueError(f"gymnasium.make({env_id!r}): {error}") from None
        except TypeError as error:
            raise ValueError(f"{env_id}: its constructor refused {sorted(kwargs)} ({error}); the adapter renders at "
                             f"image_size² through the env's width/height (MuJoCo envs take them)") from None

    def _check_frames_move(self) -> None:
        """Refuse an env whose frames stay the same over FRAME_CHECK_STEPS random steps."""
        rng = np.random.default_rng(self.reset_seed)
        observation, _ = self.env.reset(seed=self.reset_seed)
        frames, observations = [self._render()], [np.asarray(observation["observation"], np.float64).reshape(-1)]
        for _ in range(FRAME_CHECK_STEPS):
            observation = self._step(random_policy(observation, rng, self.action_size))
            frames.append(self._render())
            observations.append(np.asarray(observation["observation"], np.float64).reshape(-1))
        check_frames_move(self.env_id, np.stack(frames), np.stack(observations))

    def _step(self, action: np.ndarray) -> dict:
        """The env stepped with action [A] in [-1, 1] (mapped onto its action space); its observation."""
        low, high = self._action_low, self._action_high
        action = low + (np.clip(np.asarray(action, np.float64), -1.0, 1.0) + 1.0) * 0.5 * (high - low)
        observation, *_ = self.env.step(action.astype(self.env.action_space.dtype))
        return observation

    def _forward(self) -> None:
        if self._mujoco:
            import mujoco

            mujoco.mj_forward(self.parts.model, self.parts.data)

    def _render(self) -> np.ndarray:
        frame = render_current(self.parts.renderer) if self.parts.renderer is not None else self.env.render()
        return check_frame(self.env_id, frame, self.image_size)

    def _observe(self, observation) -> Observation:
        return Observation(frame=self._render(),
                           sim_state=np.asarray(observation["achieved_goal"], np.float32).reshape(-1))
