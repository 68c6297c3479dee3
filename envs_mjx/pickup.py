"""Visual Pickup (paper appendix D; docs/settings.md, 'Environments'): grasp a cube and lift it to a goal.

Scene (x fixed at 0 for hand and cube; the camera looks along +x at the y-z plane, +y to the
left, from the side the default light comes from): a
table plane; the hand (a palm box, drawn only) on two position-controlled slide joints
(y, z) limited to the hand box, carrying two fingers (vertical capsules) on position-
controlled slide joints along y that close on the cube from both sides; the cube (box, 4 cm)
on slide joints y, z and a hinge about x, resting on the table by contact and held by
friction when gripped. A larger intangible sphere (contype = conaffinity = 0) is drawn over
the cube for visibility, as in the paper; the cube itself is not drawn. Hand and fingers
are gravity-compensated (gravcomp). Contact pairs: finger-cube (x2), cube-table.

  action      [3] float32 in [-1, 1]: hand target (dy, dz) = 0.02 m * action[:2] per 0.1 s;
              action[2] is the gripper, absolute: -1 fully open ... +1 fully closed
  sim_state   [6] float32: hand xyz, cube xyz (x = 0 for both)
  hand box    y 0.55..0.65, z 0.05..0.13 (cube goals: the same y range; on the table
              z = 0.02, or held in the gripper z = hand z - 0.03)
  reset       hand (0, 0.6, 0.13) with the gripper open, cube on the table at (0, 0.6, 0.02)
  metrics     object_distance, hand_distance, object_lifted (cube z > 0.035),
              episode_pickup (cube lifted at some step of this episode; summing its final
              value over episodes gives the paper's total pickups), success
              (hand_distance + object_distance < 0.06), object_success (object_distance < 0.06)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs_mjx import base, scene
from envs_mjx.render import Camera

HAND_LOW = np.array([0.55, 0.05], np.float32)  # y, z
HAND_HIGH = np.array([0.65, 0.13], np.float32)
HAND_START = np.array([0.6, 0.13], np.float32)
CUBE_START = np.array([0.6, 0.02], np.float32)
CUBE_HALF = 0.02
CUBE_Y_RANGE = (0.53, 0.67)  # a rim keeps the cube where open fingers can still surround it
SPHERE_RADIUS = 0.035  # the drawn, intangible sphere over the cube
GRASP_OFFSET = 0.03  # cube centre below the hand origin when gripped
FINGER_OPEN_Y = 0.05  # finger centre from the hand centre, fully open
FINGER_RADIUS = 0.008
FINGER_HALF_LENGTH = 0.012
FINGER_TRAVEL = 0.04  # closing stroke of each finger
FINGER_TOUCH = FINGER_OPEN_Y - FINGER_RADIUS - CUBE_HALF  # stroke at which a finger touches the cube
LIFT_THRESHOLD = 0.035  # cube centre height counted as lifted (resting: 0.02, on an edge: 0.028)
SUCCESS_THRESHOLD = 0.06
AIR_GOAL_FRACTION = 0.75
AIR_HAND_Z = (0.07, 0.13)  # hand heights of in-air goals: cube bottom >= 2 cm above the table
PENETRATION_TOLERANCE = 0.002
GOAL_CANDIDATES = 8

PICKUP_CAMERA = Camera(pos=(-0.42, 0.6, 0.14), lookat=(0.0, 0.6, 0.075), up=(0.0, 0.0, 1.0), fovy_deg=31.0)

# qpos: hand_y, hand_z, finger_left, finger_right, cube_y, cube_z, cube_angle
# ctrl: hand_y, hand_z, finger_left, finger_right
QPOS_FINGERS = slice(2, 4)
QPOS_CUBE = slice(4, 6)


@dataclasses.dataclass(frozen=True)
class PickupConfig(base.EnvConfig):
    episode_length: int = 50
    control_period_s: float = 0.1
    physics_timestep_s: float = 0.01  # 0.02 lets gripped cubes shift ~1 cm in the soft contacts
    camera: Camera = PICKUP_CAMERA


def pickup_xml(timestep: float) -> str:
    finger_z = -GRASP_OFFSET
    return f"""
<mujoco model="skewfit_pickup">
  {scene.option_xml(timestep, gravity=True)}
  <default>
    <geom friction="1.0 0.005 0.0001"/>
  </default>
  <worldbody>
    <geom name="table" type="plane" pos="0 0.6 0" size="0.06 0.15 0.01" rgba="{scene.TABLE_RGBA}"
          contype="2" conaffinity="0"/>
    <body name="hand_y" pos="0 0 0" gravcomp="1">
      <joint name="hand_y" type="slide" axis="0 1 0" limited="true" range="{HAND_LOW[0]} {HAND_HIGH[0]}"/>
      <inertial pos="0 0 0" mass="0.4" diaginertia="1e-3 1e-3 1e-3"/>
      <body name="hand" gravcomp="1">
        <joint name="hand_z" type="slide" axis="0 0 1" limited="true" range="{HAND_LOW[1]} {HAND_HIGH[1]}"/>
        <inertial pos="0 0 0" mass="0.4" diaginertia="1e-3 1e-3 1e-3"/>
        <geom name="palm" type="box" pos="0 0 0.004" size="0.015 {FINGER_OPEN_Y + FINGER_RADIUS} 0.012"
              rgba="{scene.HAND_RGBA}" contype="0" conaffinity="0" mass="0"/>
        <body name="finger_left" pos="0 {-FINGER_OPEN_Y} {finger_z}" gravcomp="1">
          <joint name="finger_left" type="slide" axis="0 1 0" limited="true" range="0 {FINGER_TRAVEL}"/>
          <geom name="finger_left" type="capsule" size="{FINGER_RADIUS} {FINGER_HALF_LENGTH}" mass="0.05"
                rgba="{scene.HAND_RGBA}" contype="1" conaffinity="0" solimp="0.99 0.999 0.001"/>
        </body>
        <body name="finger_right" pos="0 {FINGER_OPEN_Y} {finger_z}" gravcomp="1">
          <joint name="finger_right" type="slide" axis="0 -1 0" limited="true" range="0 {FINGER_TRAVEL}"/>
          <geom name="finger_right" type="capsule" size="{FINGER_RADIUS} {FINGER_HALF_LENGTH}" mass="0.05"
                rgba="{scene.HAND_RGBA}" contype="1" conaffinity="0" solimp="0.99 0.999 0.001"/>
        </body>
      </body>
    </body>
    <body name="cube" pos="0 0 0">
      <joint name="cube_y" type="slide" axis="0 1 0" limited="true" range="{CUBE_Y_RANGE[0]} {CUBE_Y_RANGE[1]}"/>
      <joint name="cube_z" type="slide" axis="0 0 1"/>
      <joint name="cube_angle" type="hinge" axis="1 0 0"/>
      <geom name="cube" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="0.03" group="3"
            contype="0" conaffinity="3"/>
      <geom name="cube_marker" type="sphere" size="{SPHERE_RADIUS}" rgba="{scene.OBJECT_RGBA}"
            contype="0" conaffinity="0" mass="0"/>
    </body>
  </worldbody>
  <actuator>
    <position name="hand_y" joint="hand_y" kp="1500" dampratio="1" ctrlrange="{HAND_LOW[0]} {HAND_HIGH[0]}"
              forcelimited="true" forcerange="-40 40"/>
    <position name="hand_z" joint="hand_z" kp="1500" dampratio="1" ctrlrange="{HAND_LOW[1]} {HAND_HIGH[1]}"
              forcelimited="true" forcerange="-40 40"/>
    <position name="finger_left" joint="finger_left" kp="300" dampratio="1" ctrlrange="0 {FINGER_TRAVEL}"
              forcelimited="true" forcerange="-12 12"/>
    <position name="finger_right" joint="finger_right" kp="300" dampratio="1" ctrlrange="0 {FINGER_TRAVEL}"
              forcelimited="true" forcerange="-12 12"/>
  </actuator>
</mujoco>"""


def pickup_metrics(sim_state: jax.Array, goal_sim_state: jax.Array, picked_up_before: jax.Array) -> dict[str, jax.Array]:
    """[6] states (hand xyz, cube xyz) -> distances (m), lift flags, successes."""
    object_distance = jnp.linalg.norm(sim_state[3:6] - goal_sim_state[3:6])
    hand_distance = jnp.linalg.norm(sim_state[:3] - goal_sim_state[:3])
    lifted = (sim_state[5] > LIFT_THRESHOLD).astype(jnp.float32)
    return dict(object_distance=object_distance, hand_distance=hand_distance, object_lifted=lifted,
                episode_pickup=jnp.maximum(picked_up_before, lifted),
                success=(object_distance + hand_distance < SUCCESS_THRESHOLD).astype(jnp.float32),
                object_success=(object_distance < SUCCESS_THRESHOLD).astype(jnp.float32))


def held_configuration(hand_yz: jax.Array) -> tuple[jax.Array, jax.Array]:
    """qpos [7], ctrl [4] with the cube gripped (fingers 0.5 mm into it, commanded closed)."""
    closure = FINGER_TOUCH + 0.0005
    qpos = jnp.array([hand_yz[0], hand_yz[1], closure, closure, hand_yz[0], hand_yz[1] - GRASP_OFFSET, 0.0])
    ctrl = jnp.array([hand_yz[0], hand_yz[1], FINGER_TRAVEL, FINGER_TRAVEL])
    return qpos, ctrl


def resting_configuration(hand_yz: jax.Array, cube_y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """qpos [7], ctrl [4] with the cube on the table and the gripper open."""
    qpos = jnp.array([hand_yz[0], hand_yz[1], 0.0, 0.0, cube_y, CUBE_HALF, 0.0])
    ctrl = jnp.array([hand_yz[0], hand_yz[1], 0.0, 0.0])
    return qpos, ctrl


class PickupEnv(base.GoalEnv):
    """Visual Pickup. See the module docstring for qpos / ctrl layouts."""

    reset_free = False
    sim_state_size = 6
    action_dim = 3

    def __init__(self, config: PickupConfig = PickupConfig(), goal_source: base.GoalSource | None = None):
        if not isinstance(config, PickupConfig):
            raise ValueError(f"config={config!r}: need a PickupConfig")
        super().__init__(config, goal_source)

    def scene_xml(self) -> str:
        return pickup_xml(self.config.physics_timestep_s)

    def initial_qpos_ctrl(self):
        qpos = np.array([HAND_START[0], HAND_START[1], 0.0, 0.0, CUBE_START[0], CUBE_START[1], 0.0], np.float32)
        return qpos, np.array([HAND_START[0], HAND_START[1], 0.0, 0.0], np.float32)

    def action_to_ctrl(self, ctrl: jax.Array, action: jax.Array) -> jax.Array:
        action = jnp.clip(action, -1.0, 1.0)
        hand = base.move_target(ctrl[:2], action[:2], self.config.action_scale_m, HAND_LOW, HAND_HIGH)
        closure = (action[2] + 1.0) / 2.0 * FINGER_TRAVEL
        return jnp.concatenate([hand, jnp.stack([closure, closure])])

    def sim_state_of(self, data: mjx.Data) -> jax.Array:
        qpos = data.qpos
        zero = jnp.zeros((), qpos.dtype)
        return jnp.stack([zero, qpos[0], qpos[1], zero, qpos[4], qpos[5]]).astype(jnp.float32)

    def task_metrics(self, sim_state, goal_sim_state, prev_metrics, step_count):
        before = jnp.zeros((), jnp.float32) if prev_metrics is None else prev_metrics["episode_pickup"]
        return pickup_metrics(sim_state, goal_sim_state, before)

    def reward_of(self, metrics: Mapping[str, jax.Array]) -> jax.Array:
        return -metrics["object_distance"] - metrics["hand_distance"]

    def configuration_is_valid(self, qpos: jax.Array, ctrl: jax.Array) -> jax.Array:
        data = self.data_from_configuration(qpos, ctrl)
        return jnp.min(data._impl.contact.dist) >= -PENETRATION_TOLERANCE

    def sample_air_goal(self, rng: jax.Array):
        """Cube held in the gripper with the hand uniform over y in the hand box and z in
        AIR_HAND_Z. Returns (qpos, ctrl, valid)."""
        hand = jax.random.uniform(rng, (2,), minval=np.array([HAND_LOW[0], AIR_HAND_Z[0]]),
                                  maxval=np.array([HAND_HIGH[0], AIR_HAND_Z[1]]))
        qpos, ctrl = held_configuration(hand)
        return qpos, ctrl, self.configuration_is_valid(qpos, ctrl)

    def sample_ground_goal(self, rng: jax.Array):
        """Cube on the table (y uniform in the hand box's range), hand uniform in its box,
        gripper open, fingers clear of the cube: the first valid of GOAL_CANDIDATES draws
        (valid False only if none is)."""
        hand_key, cube_key = jax.random.split(rng)
        hands = jax.random.uniform(hand_key, (GOAL_CANDIDATES, 2), minval=HAND_LOW, maxval=HAND_HIGH)
        cube_ys = jax.random.uniform(cube_key, (GOAL_CANDIDATES,), minval=HAND_LOW[0], maxval=HAND_HIGH[0])
        qpos, ctrl = jax.vmap(resting_configuration)(hands, cube_ys)
        valid = jax.vmap(self.configuration_is_valid)(qpos, ctrl)
        index = base.first_valid(valid)
        return qpos[index], ctrl[index], valid[index]

    def sample_goal_configuration(self, rng: jax.Array):
        """75% cube held in the air, 25% cube on the table (the evaluation mixture)."""
        kind_key, air_key, ground_key = jax.random.split(rng, 3)
        air = self.sample_air_goal(air_key)
        ground = self.sample_ground_goal(ground_key)
        in_air = jax.random.uniform(kind_key) < AIR_GOAL_FRACTION
        return jax.tree.map(lambda a, g: jnp.where(in_air, a, g), air, ground)

    def settle_candidate(self, rng: jax.Array, group) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(qpos, ctrl, valid) of a goal candidate to settle: group 0 the cube in the air, 1 on the table."""
        air, ground = self.sample_air_goal(rng), self.sample_ground_goal(rng)
        return jax.tree.map(lambda a, g: jnp.where(group == 0, a, g), air, ground)

    def eval_goal_set(self, rng: jax.Array, num_goals: int) -> base.Goal:
        """Settled, rendered evaluation goals [num_goals], exactly round(75%) in the air,
        in random order (see make_eval_goal_set)."""
        goal_key, order_key = jax.random.split(rng)
        num_air = int(round(AIR_GOAL_FRACTION * num_goals))
        goals = base.make_settled_goal_set(self, goal_key, (num_air, num_goals - num_air), self.settle_candidate)
        order = jax.random.permutation(order_key, num_goals)
        return jax.tree.map(lambda leaf: leaf[order], goals)


EVAL_GOAL_SEED = 2020


def make_eval_goal_set(env: PickupEnv, num_goals: int = 100, seed: int = EVAL_GOAL_SEED) -> base.Goal:
    """Evaluation goals [num_goals]: round(75%) with the cube held in the gripper in the air,
    the rest with the cube on the table, each settled in the simulator (a held cube must
    stay in the grip) and rendered; shuffled with the fixed seed."""
    return env.eval_goal_set(jax.random.PRNGKey(seed), num_goals)


def scripted_pickup_action(state: base.GoalEnvState, action_scale: float = 0.02) -> jax.Array:
    """Grasp the cube, carry it to its goal, release it there if the goal is on the table,
    then bring the hand to its goal. [3] action, pure and stateless:

    cube at a table goal -> open, rise when low, go above the goal hand position, lower;
    gripped (fingers closed, hand at the grasp pose) -> closed, carry the hand to the
    position that puts the cube at its goal; at the grasp pose -> close; else -> open, go
    above the cube (rising first when low) and lower to the grasp pose."""
    hand, cube = state.sim_state[1:3], state.sim_state[4:6]
    goal_hand, goal_cube = state.goal.sim_state[1:3], state.goal.sim_state[4:6]
    closure = state.pipeline_state.qpos[QPOS_FINGERS]
    clear_z = 0.1  # finger bottoms 1 cm above a resting cube's top
    grasp_pose = cube + jnp.array([0.0, GRASP_OFFSET])
    at_grasp = jnp.all(jnp.abs(hand - grasp_pose) < 0.006)
    # Held cubes creep down in the soft friction contacts (~2 mm/s): allow 1.5 cm of offset.
    holds = (jnp.abs(hand[0] - cube[0]) < 0.01) & (jnp.abs(hand[1] - grasp_pose[1]) < 0.015)
    gripped = holds & (jnp.min(closure) > FINGER_TOUCH - 0.006)
    goal_on_table = goal_cube[1] < LIFT_THRESHOLD
    cube_at_goal = jnp.linalg.norm(cube - goal_cube) < 0.01
    low = hand[1] < clear_z - 0.005

    def rise_then(target):
        far = jnp.abs(hand[0] - target[0]) > 0.006
        return jnp.where(low & far, jnp.array([hand[0], clear_z]), target)

    released = cube_at_goal & goal_on_table
    fingers_open = jnp.max(closure) < 0.004
    above_goal_hand = jnp.array([goal_hand[0], jnp.maximum(goal_hand[1], clear_z)])
    to_goal_hand = rise_then(jnp.where(jnp.abs(hand[0] - goal_hand[0]) < 0.006, goal_hand, above_goal_hand))
    retreat_target = jnp.where(fingers_open, to_goal_hand, hand)  # open the gripper first, then go
    carry_target = hand + (goal_cube - cube)  # servo on the cube itself (compensates creep)
    above_cube = jnp.abs(hand[0] - cube[0]) < 0.006
    above_cube_target = rise_then(jnp.array([cube[0], jnp.maximum(hand[1], clear_z)]))
    approach_target = jnp.where(above_cube, grasp_pose, above_cube_target)
    target = jnp.where(released, retreat_target,
                       jnp.where(gripped, carry_target, jnp.where(at_grasp, hand, approach_target)))
    grip = jnp.where(released, -1.0, jnp.where(gripped | at_grasp, 1.0, -1.0))
    move = scene.proportional_action(hand, jnp.clip(target, HAND_LOW, HAND_HIGH), action_scale)
    return jnp.concatenate([move, jnp.array([grip])])
