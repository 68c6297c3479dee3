"""Visual Door on MuJoCo's own C simulator (`mujoco.mj_step`) and renderer (`mujoco.Renderer`),
as a `HostEnv`: the same scene (`envs_mjx.door.door_xml`), actuators, action map, control
period and substeps as `envs_mjx.door.DoorEnv` on MJX, outside JAX.

    from envs_mjx.host.mujoco_scene import MuJoCoDoor
    env = HostGoalEnv(MuJoCoDoor, episode_length=100)     # what the learner trains on

Physics: each step moves the hand targets by 0.02 m · action, interpolated linearly over the
substeps as on MJX, then `mj_kinematics` (as `GoalEnv.physics_step` ends with
`mjx.kinematics`). The two engines agree on this scene to the tolerance
tests/test_host_envs.py states (they differ in floating-point order and MJX runs float32).

Rendering: a fixed camera with the MJX camera's eye, target, up and vertical field of view,
OpenGL through EGL (or OSMesa: MUJOCO_GL=osmesa) without a display; shadows, reflections,
skybox and multisampling are off (the frame is 48 x 48 and 3-5x faster so). MuJoCo's
headlight and lighting make the colours differ from the project's ray caster (docs/scenes.md
shows both).

Settable: `get_state` is MuJoCo's full physics state plus the solver's warm start
(`mj_getState`), so a run on it resumes bit-identically.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

from envs_mjx.door import (
    ANGLE_RANGE,
    HAND_HIGH,
    HAND_LOW,
    HAND_START,
    SUCCESS_THRESHOLD,
    DoorConfig,
    DoorEnv,
    door_xml,
    make_eval_goal_set,
)
from envs_mjx.host.interface import Observation
from envs_mjx.render import Camera

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_WARMSTART | mujoco.mjtState.mjSTATE_CTRL
CAMERA_NAME = "skewfit_camera"


def camera_xml(camera: Camera) -> str:
    """An MJCF <camera> with `camera`'s eye, target, up and vertical field of view."""
    pos = np.asarray(camera.pos, np.float64)
    forward = np.asarray(camera.lookat, np.float64) - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(camera.up, np.float64))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    numbers = lambda values: " ".join(f"{v:.9g}" for v in values)  # noqa: E731
    return (f'<camera name="{CAMERA_NAME}" pos="{numbers(pos)}" xyaxes="{numbers(right)} {numbers(up)}" '
            f'fovy="{camera.fovy_deg:.9g}"/>')


def scene_with_camera(xml: str, camera: Camera) -> str:
    return xml.replace("</worldbody>", f"  {camera_xml(camera)}\n  </worldbody>", 1)


def door_metrics(sim_state: np.ndarray, goal_sim_state: np.ndarray) -> dict[str, float]:
    """numpy twin of `envs_mjx.door.door_metrics`."""
    angle_difference = float(abs(sim_state[3] - goal_sim_state[3]))
    return {"angle_difference": angle_difference,
            "hand_distance": float(np.linalg.norm(sim_state[:3] - goal_sim_state[:3])),
            "success": float(angle_difference < SUCCESS_THRESHOLD)}


def fast_visual_settings(model: mujoco.MjModel) -> None:
    """No multisampling (offscreen samples 0): a 48 x 48 frame needs none."""
    model.vis.quality.offsamples = 0


class MuJoCoDoor:
    """`HostEnv`: Visual Door on mujoco.mj_step + mujoco.Renderer (module docstring)."""

    metric_names = ("angle_difference", "hand_distance", "success")
    sim_state_size = 4
    action_size = 3
    reset_free = True
    control_period_s = None
    observation_dtype = np.uint8

    def __init__(self, config: DoorConfig | None = None, render: bool = True):
        """render=False: no renderer (frames are zeros): the physics alone, without OpenGL.
        config: the MJX Door's (default DoorConfig())."""
        config = DoorConfig() if config is None else config
        if not isinstance(config, DoorConfig):
            raise ValueError(f"config={config!r}: need a DoorConfig")
        self.config = config
        self.observation_shape = (config.camera.height, config.camera.width, 3)
        self.model = mujoco.MjModel.from_xml_string(scene_with_camera(door_xml(config.physics_timestep_s,
                                                                               config.draw_arm), config.camera))
        self.model.opt.timestep = config.physics_timestep_s
        self.model.opt.iterations = config.solver_iterations
        self.model.opt.ls_iterations = config.line_search_iterations
        fast_visual_settings(self.model)
        self.data = mujoco.MjData(self.model)
        self.renderer = None
        self._state_size = mujoco.mj_stateSize(self.model, STATE_SPEC)
        self._mjx_goal_env = None
        if render:
            self._start_renderer()

    def _start_renderer(self) -> None:
        config = self.config
        try:
            self.renderer = mujoco.Renderer(self.model, config.camera.height, config.camera.width)
        except Exception as error:
            raise RuntimeError(f"mujoco.Renderer could not start ({type(error).__name__}: {error}) with "
                               f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}: headless rendering needs EGL "
                               f"(libegl1, Mesa) or MUJOCO_GL=osmesa (libosmesa6), set before mujoco is imported"
                               ) from None
        self.scene_option = mujoco.MjvOption()
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self.renderer.scene.flags[flag] = False

    # ----- HostEnv ----------------------------------------------------------------------
    def reset(self) -> Observation:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = np.concatenate([HAND_START, [0.0]])
        self.data.ctrl[:] = HAND_START
        mujoco.mj_forward(self.model, self.data)
        return self.observe()

    def begin_episode(self) -> Observation:
        return self.observe() if self.reset_free else self.reset()

    def step(self, action: np.ndarray) -> Observation:
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        start = self.data.ctrl.copy()
        target = np.clip(start + self.config.action_scale_m * action, HAND_LOW, HAND_HIGH)
        substeps = self.config.n_substeps
        for k in range(substeps):
            self.data.ctrl[:] = start + (k + 1.0) / substeps * (target - start)
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_kinematics(self.model, self.data)
        return self.observe()

    def metrics(self, sim_state, goal_sim_state) -> dict[str, float]:
        return door_metrics(np.asarray(sim_state), np.asarray(goal_sim_state))

    def goals(self, num_goals: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """The MJX door's settled evaluation goals (`envs_mjx.door.make_eval_goal_set`: the
        same states for a seed), each rendered here by mujoco.Renderer."""
        if self._mjx_goal_env is None:
            self._mjx_goal_env = DoorEnv(DoorConfig(episode_length=self.config.episode_length, observation="sim_state",
                                                    render_images=False))
        sim_states = np.asarray(make_eval_goal_set(self._mjx_goal_env, num_goals, seed).sim_state, np.float32)
        saved = self.get_state()
        frames = np.stack([self.render_configuration(s) for s in sim_states])
        self.set_state(saved)
        return sim_states, frames

    def close(self) -> None:
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()
            self.renderer = None

    def get_state(self) -> np.ndarray:
        state = np.empty(self._state_size, np.float64)
        mujoco.mj_getState(self.model, self.data, state, STATE_SPEC)
        return state

    def set_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, np.asarray(state, np.float64), STATE_SPEC)
        mujoco.mj_kinematics(self.model, self.data)

    # ----- parts --------------------------------------------------------------------------
    def sim_state(self) -> np.ndarray:
        return self.data.qpos[:4].astype(np.float32)

    def render(self) -> np.ndarray:
        if self.renderer is None:
            return np.zeros(self.observation_shape, np.uint8)
        self.renderer.update_scene(self.data, camera=CAMERA_NAME, scene_option=self.scene_option)
        return self.renderer.render().copy()

    def observe(self) -> Observation:
        return Observation(frame=self.render(), sim_state=self.sim_state())

    def render_configuration(self, sim_state: np.ndarray) -> np.ndarray:
        """The frame of hand xyz + door angle `sim_state` [4] at rest (targets on the hand)."""
        angle = float(np.clip(sim_state[3], *ANGLE_RANGE))
        self.data.qpos[:] = np.concatenate([sim_state[:3], [angle]])
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = sim_state[:3]
        mujoco.mj_forward(self.model, self.data)
        return self.render()
