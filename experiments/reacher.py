"""Skew-Fit on an environment of your own: a two-link reacher seen from above, from pixels.

    python -m experiments.reacher --preset quick --out results/reacher     # ~5 minutes on 2 CPU cores
    python -m experiments.reacher --out results/reacher                    # 100 epochs, a GPU

The whole recipe, all in this file:
  1. the scene as MJCF (`reacher_xml`: boxes, spheres, capsules and planes are what the
     renderer draws), its camera, and a `GoalEnv` subclass that says how actions move the
     actuators, what the task's state is, the metrics, and how to draw a goal state;
  2. the task's Skew-Fit settings (`ImageTaskSettings`: horizon, VAE beta and latent size,
     alpha, VAE schedule, where exploration goals come from, epochs, the headline metric);
  3. `presets.register_image_task(settings, make_env)` and `presets.main`: the same command
     line, presets, outputs, videos, checkpoints and `experiments.evaluate` as Door.
The learner never sees the simulator state: it trains on the 48 x 48 frames, and the
metrics (fingertip distance) are only reported.

Scene: two capsule links of 0.1 m on hinge joints about z, position-controlled, no gravity
and no contacts (nothing touches); the fingertip is a red sphere. Actions move the joint
targets by up to 0.2 rad per 0.1 s step; goals are joint configurations drawn uniformly from
the joint ranges, so goal fingertips cover a ring around the base.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import base, scene
from envs_mjx.render import Camera
from experiments.runner import presets

LINK_LENGTH = 0.1
JOINT_LOW = np.array([-np.pi, -2.6], np.float32)
JOINT_HIGH = np.array([np.pi, 2.6], np.float32)
JOINT_START = np.array([0.0, 0.0], np.float32)
ACTION_SCALE_RAD = 0.2
CAMERA = Camera(pos=(0.0, 0.0, 0.55), lookat=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fovy_deg=45.0)


@dataclasses.dataclass(frozen=True)
class ReacherConfig(base.EnvConfig):
    episode_length: int = 50
    camera: Camera = CAMERA


def reacher_xml(timestep: float) -> str:
    return f"""
<mujoco model="reacher">
  {scene.option_xml(timestep, gravity=False)}
  <worldbody>
    <geom name="table" type="plane" size="0.25 0.25 0.01" rgba="{scene.TABLE_RGBA}" contype="0" conaffinity="0"/>
    <body name="link1" pos="0 0 0.02">
      <joint name="shoulder" type="hinge" axis="0 0 1" limited="true" range="{JOINT_LOW[0]} {JOINT_HIGH[0]}" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 {LINK_LENGTH} 0 0" size="0.012" mass="0.2" rgba="{scene.HAND_RGBA}"
            contype="0" conaffinity="0"/>
      <body name="link2" pos="{LINK_LENGTH} 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" limited="true" range="{JOINT_LOW[1]} {JOINT_HIGH[1]}" damping="0.05"/>
        <geom type="capsule" fromto="0 0 0 {LINK_LENGTH} 0 0" size="0.01" mass="0.1" rgba="{scene.HANDLE_RGBA}"
              contype="0" conaffinity="0"/>
        <geom name="fingertip" type="sphere" pos="{LINK_LENGTH} 0 0" size="0.018" mass="0.02"
              rgba="{scene.OBJECT_RGBA}" contype="0" conaffinity="0"/>
      </body>
    </body>
    <geom name="base" type="sphere" pos="0 0 0.02" size="0.02" rgba="{scene.DOOR_RGBA}" contype="0" conaffinity="0"/>
  </worldbody>
  <actuator>
    <position joint="shoulder" kp="2" dampratio="1" ctrlrange="{JOINT_LOW[0]} {JOINT_HIGH[0]}"/>
    <position joint="elbow" kp="1" dampratio="1" ctrlrange="{JOINT_LOW[1]} {JOINT_HIGH[1]}"/>
  </actuator>
</mujoco>"""


def fingertip(joint_angles: jax.Array) -> jax.Array:
    """[2] fingertip xy (m) of joint angles [2] (planar forward kinematics)."""
    shoulder, elbow = joint_angles[0], joint_angles[1]
    return LINK_LENGTH * jnp.stack([jnp.cos(shoulder) + jnp.cos(shoulder + elbow),
                                    jnp.sin(shoulder) + jnp.sin(shoulder + elbow)])


class ReacherEnv(base.GoalEnv):
    """qpos = [shoulder, elbow], ctrl = their targets; sim_state [4] = fingertip xy, joint angles."""

    reset_free = False
    sim_state_size = 4
    action_dim = 2

    def __init__(self, config: ReacherConfig = ReacherConfig(), goal_source: base.GoalSource | None = None):
        super().__init__(config, goal_source)

    def scene_xml(self) -> str:
        return reacher_xml(self.config.physics_timestep_s)

    def initial_qpos_ctrl(self):
        return JOINT_START.copy(), JOINT_START.copy()

    def action_to_ctrl(self, ctrl, action):
        return base.move_target(ctrl, action, ACTION_SCALE_RAD, JOINT_LOW, JOINT_HIGH)

    def sim_state_of(self, data):
        angles = data.qpos[:2].astype(jnp.float32)
        return jnp.concatenate([fingertip(angles), angles])

    def task_metrics(self, sim_state, goal_sim_state, prev_metrics, step_count):
        distance = jnp.linalg.norm(sim_state[:2] - goal_sim_state[:2])
        return {"tip_distance": distance, "success": (distance < 0.02).astype(jnp.float32)}

    def reward_of(self, metrics):
        return -metrics["tip_distance"]

    def sample_goal_configuration(self, rng):
        angles = jax.random.uniform(rng, (2,), minval=JOINT_LOW, maxval=JOINT_HIGH)
        return angles, angles, jnp.asarray(True)


SETTINGS = presets.ImageTaskSettings(
    name="reacher", episode_length=50, beta=20.0, latent_dim=4, alpha=-1.0, vae_schedule_number=2,
    goal_source="prior", epochs=100, headline_metric="final_tip_distance")
presets.register_image_task(SETTINGS, lambda episode_length: ReacherEnv(ReacherConfig(episode_length=episode_length)))


def build_task(args):
    return presets.build_image_task("reacher", args)


def main(argv=None):
    return presets.main("reacher", __doc__, argv)


if __name__ == "__main__":
    main()
