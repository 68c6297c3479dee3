"""Visual Door (paper appendix D; docs/settings.md, 'Environments'): hook a door handle and pull the door open
to a goal angle. Reset-free: episodes never move the hand or the door back.

Scene (robot base frame, +y away from the robot): a door panel (box, 26 x 2 x 30 cm) on a
vertical hinge at (0.12, 0.68) that opens towards the robot (angle 0..0.83 rad, joint
limit; damping and dry friction keep it where it is left). A handle bar (capsule) runs
parallel to the panel 8 cm in front of it, 6 cm above the table, on two standoffs (boxes).
The hand is a sphere (radius 2.5 cm) on three position-controlled slide joints (x, y, z)
limited to the hand box, with a hook (capsule, 8 cm long) hanging below it: lowered between
panel and bar, the hook pulls the bar when the hand moves towards the robot; the hand
sphere pushes the panel shut. A flat marker on the table below the hand (drawn, never
colliding) shows the hand's x, y in the image. Gravity is off (the hinge is vertical and
the hand is servoed). Contact pairs: hand-panel, hook-{panel, bar, standoffs}.

  action      [3] float32 in [-1, 1]: hand target (dx, dy, dz) = 0.02 m * action per 0.15 s
  sim_state   [4] float32: hand xyz, door angle (rad)
  hand box    x -0.1..0.05, y 0.45..0.65, z 0.1..0.25
  start       hand (-0.025, 0.55, 0.175), door closed (first reset only)
  metrics     angle_difference, hand_distance, success (angle_difference < 0.02)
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

HAND_LOW = np.array([-0.1, 0.45, 0.1], np.float32)
HAND_HIGH = np.array([0.05, 0.65, 0.25], np.float32)
HAND_START = np.array([-0.025, 0.55, 0.175], np.float32)
ANGLE_RANGE = (0.0, 0.83)
HINGE_XY = np.array([0.12, 0.68], np.float32)
PANEL_WIDTH = 0.26
PANEL_HALF_THICKNESS = 0.01
PANEL_HEIGHT = 0.3
BAR_OFFSET = 0.08  # handle bar centre, in front of the hinge line
BAR_HEIGHT = 0.06
BAR_RADIUS = 0.01
BAR_SPAN = (0.10, 0.24)  # distance of the bar's ends from the hinge, along the panel
HAND_RADIUS = 0.025
HOOK_LENGTH = 0.07
HOOK_RADIUS = 0.01
SUCCESS_THRESHOLD = 0.02  # rad, on angle_difference (docs/settings.md, 'Evaluation')
GOAL_CANDIDATES = 128  # hand draws per goal (analytic in-front test)
GOAL_CONTACT_CHECKS = 8  # of those, checked for contacts with mjx.forward
PENETRATION_TOLERANCE = 0.001  # metres; deeper contacts make a goal candidate invalid
GOAL_CLEARANCE = PANEL_HALF_THICKNESS + HAND_RADIUS + 0.005  # goal hand centres this far in front of the door plane

DOOR_CAMERA = Camera(pos=(-0.4, 0.2, 0.62), lookat=(-0.01, 0.58, 0.11), up=(0.0, 0.0, 1.0), fovy_deg=40.0)


@dataclasses.dataclass(frozen=True)
class DoorConfig(base.EnvConfig):
    """Door's settings. draw_arm: also draw a forearm, a capsule (2 cm radius, 17 cm) rising from
    the hand towards the robot and up, as multiworld's Sawyer arm links are in view; drawn only
    (no mass, no contacts), so the physics is the same either way and only the images change."""

    episode_length: int = 100
    control_period_s: float = 0.15
    physics_timestep_s: float = 0.025
    camera: Camera = DOOR_CAMERA
    draw_arm: bool = False


FOREARM_FROM = (0.0, -0.02, 0.02)  # hand frame: just behind and above the hand sphere's centre
FOREARM_TO = (0.0, -0.11, 0.17)
FOREARM_RADIUS = 0.02


def door_xml(timestep: float, draw_arm: bool = False) -> str:
    bar_y = -BAR_OFFSET
    forearm = ""
    if draw_arm:
        forearm = (f'<geom name="forearm" type="capsule" fromto="{" ".join(map(str, FOREARM_FROM + FOREARM_TO))}" '
                   f'size="{FOREARM_RADIUS}" mass="0" rgba="{scene.ARM_RGBA}" contype="0" conaffinity="0"/>')
    standoff_half_length = (BAR_OFFSET - PANEL_HALF_THICKNESS) / 2
    standoff_y = -(PANEL_HALF_THICKNESS + standoff_half_length)
    hook_bottom = -HOOK_LENGTH
    return f"""
<mujoco model="skewfit_door">
  {scene.option_xml(timestep, gravity=False)}
  <default>
    <geom friction="0.3 0.005 0.0001"/>  <!-- smooth hook and handle: no sticking and dragging -->
  </default>
  <worldbody>
    <geom name="table" type="plane" pos="0 0.58 0" size="0.3 0.22 0.01" rgba="{scene.TABLE_RGBA}"
          contype="0" conaffinity="0"/>
    <body name="hand_x" pos="0 0 0">
      <joint name="hand_x" type="slide" axis="1 0 0" limited="true" range="{HAND_LOW[0]} {HAND_HIGH[0]}"/>
      <inertial pos="0 0 0" mass="0.4" diaginertia="1e-3 1e-3 1e-3"/>
      <body name="hand_y">
        <joint name="hand_y" type="slide" axis="0 1 0" limited="true" range="{HAND_LOW[1]} {HAND_HIGH[1]}"/>
        <inertial pos="0 0 0" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
        <geom name="hand_marker" type="box" pos="0 0 0.001" size="0.018 0.018 0.001" rgba="{scene.MARKER_RGBA}"
              contype="0" conaffinity="0" mass="0"/>
        <body name="hand">
          <joint name="hand_z" type="slide" axis="0 0 1" limited="true" range="{HAND_LOW[2]} {HAND_HIGH[2]}"/>
          <geom name="hand" type="sphere" size="{HAND_RADIUS}" mass="0.3" rgba="{scene.HAND_RGBA}"
                contype="1" conaffinity="0"/>
          <geom name="hook" type="capsule" fromto="0 0 0 0 0 {hook_bottom}" size="{HOOK_RADIUS}" mass="0.05"
                rgba="{scene.HAND_RGBA}" contype="2" conaffinity="0"/>
          {forearm}
        </body>
      </body>
    </body>
    <body name="door" pos="{HINGE_XY[0]} {HINGE_XY[1]} 0">
      <joint name="door_hinge" type="hinge" axis="0 0 1" limited="true" range="{ANGLE_RANGE[0]} {ANGLE_RANGE[1]}"
             damping="2" frictionloss="0.3" armature="0.01"/>
      <geom name="panel" type="box" pos="{-PANEL_WIDTH / 2} 0 {PANEL_HEIGHT / 2}"
            size="{PANEL_WIDTH / 2} {PANEL_HALF_THICKNESS} {PANEL_HEIGHT / 2}" density="500"
            rgba="{scene.DOOR_RGBA}" contype="0" conaffinity="3"/>
      <geom name="bar" type="capsule" fromto="{-BAR_SPAN[1]} {bar_y} {BAR_HEIGHT} {-BAR_SPAN[0]} {bar_y} {BAR_HEIGHT}"
            size="{BAR_RADIUS}" density="500" rgba="{scene.HANDLE_RGBA}" contype="0" conaffinity="2"/>
      <geom name="standoff_outer" type="box" pos="{-BAR_SPAN[1]} {standoff_y} {BAR_HEIGHT}"
            size="0.012 {standoff_half_length} 0.01" density="500" rgba="{scene.HANDLE_RGBA}"
            contype="0" conaffinity="2"/>
      <geom name="standoff_inner" type="box" pos="{-BAR_SPAN[0]} {standoff_y} {BAR_HEIGHT}"
            size="0.012 {standoff_half_length} 0.01" density="500" rgba="{scene.HANDLE_RGBA}"
            contype="0" conaffinity="2"/>
    </body>
  </worldbody>
  <actuator>
    <position name="hand_x" joint="hand_x" kp="1500" dampratio="1" ctrlrange="{HAND_LOW[0]} {HAND_HIGH[0]}"
              forcelimited="true" forcerange="-25 25"/>
    <position name="hand_y" joint="hand_y" kp="1500" dampratio="1" ctrlrange="{HAND_LOW[1]} {HAND_HIGH[1]}"
              forcelimited="true" forcerange="-25 25"/>
    <position name="hand_z" joint="hand_z" kp="1500" dampratio="1" ctrlrange="{HAND_LOW[2]} {HAND_HIGH[2]}"
              forcelimited="true" forcerange="-25 25"/>
  </actuator>
</mujoco>"""


def door_metrics(sim_state: jax.Array, goal_sim_state: jax.Array) -> dict[str, jax.Array]:
    """[4] states (hand xyz, angle) -> angle difference (rad), hand distance (m), success."""
    angle_difference = jnp.abs(sim_state[3] - goal_sim_state[3])
    hand_distance = jnp.linalg.norm(sim_state[:3] - goal_sim_state[:3])
    return dict(angle_difference=angle_difference, hand_distance=hand_distance,
                success=(angle_difference < SUCCESS_THRESHOLD).astype(jnp.float32))


def door_point(angle: jax.Array, along: float | jax.Array, in_front: float | jax.Array) -> jax.Array:
    """World xy [2] of the point `along` metres from the hinge along the panel and
    `in_front` metres in front of the hinge line (towards the robot), door at `angle`."""
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    local = jnp.array([-along, -in_front])
    return HINGE_XY + jnp.array([cos * local[0] - sin * local[1], sin * local[0] + cos * local[1]])


def door_frame_coordinates(hand_xy: jax.Array, angle: jax.Array) -> jax.Array:
    """Hand xy [2] -> (along the panel from the hinge, in front of the hinge line) [2]."""
    relative = hand_xy - HINGE_XY
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    local_x = cos * relative[0] + sin * relative[1]
    local_y = -sin * relative[0] + cos * relative[1]
    return jnp.array([-local_x, -local_y])


class DoorEnv(base.GoalEnv):
    """Visual Door. qpos = [hand_x, hand_y, hand_z, angle], ctrl = hand target [x, y, z]."""

    reset_free = True
    sim_state_size = 4
    action_dim = 3

    def __init__(self, config: DoorConfig = DoorConfig(), goal_source: base.GoalSource | None = None):
        if not isinstance(config, DoorConfig):
            raise ValueError(f"config={config!r}: need a DoorConfig")
        super().__init__(config, goal_source)

    def scene_xml(self) -> str:
        return door_xml(self.config.physics_timestep_s, self.config.draw_arm)

    def initial_qpos_ctrl(self):
        return np.concatenate([HAND_START, [0.0]]).astype(np.float32), HAND_START.copy()

    def action_to_ctrl(self, ctrl: jax.Array, action: jax.Array) -> jax.Array:
        return base.move_target(ctrl, action, self.config.action_scale_m, HAND_LOW, HAND_HIGH)

    def sim_state_of(self, data: mjx.Data) -> jax.Array:
        return data.qpos[:4].astype(jnp.float32)

    def task_metrics(self, sim_state, goal_sim_state, prev_metrics, step_count):
        return door_metrics(sim_state, goal_sim_state)

    def reward_of(self, metrics: Mapping[str, jax.Array]) -> jax.Array:
        return -metrics["angle_difference"] - metrics["hand_distance"]

    def sample_goal_configuration(self, rng: jax.Array, angle: jax.Array | None = None):
        """Angle uniform in 0..0.83 (or `angle`); for it, the first hand position (uniform in the hand
        box) that configuration_is_valid accepts: of GOAL_CANDIDATES draws, the first
        GOAL_CONTACT_CHECKS that are far enough in front of the door (cheap, analytic) are
        checked for contacts with mjx.forward. valid is False only if none passes: at the
        widest angle ~10% of the box is in front and most of that is free, so that has
        probability ~1e-5 there (far less at smaller angles)."""
        angle_key, hand_key = jax.random.split(rng)
        if angle is None:
            angle = jax.random.uniform(angle_key, (), minval=ANGLE_RANGE[0], maxval=ANGLE_RANGE[1])
        hands = jax.random.uniform(hand_key, (GOAL_CANDIDATES, 3), minval=HAND_LOW, maxval=HAND_HIGH)
        in_front = jax.vmap(lambda hand: door_frame_coordinates(hand[:2], angle)[1] >= GOAL_CLEARANCE)(hands)
        checked = jnp.argsort(~in_front, stable=True)[:GOAL_CONTACT_CHECKS]  # first in-front draws
        qpos = jnp.concatenate([hands[checked], jnp.full((GOAL_CONTACT_CHECKS, 1), angle)], axis=-1)
        valid = jax.vmap(self.configuration_is_valid)(qpos)
        index = base.first_valid(valid)
        return qpos[index], qpos[index, :3], valid[index]

    def sample_reach_goal(self, rng: jax.Array) -> base.Goal:
        """A goal only the hand has to reach: the door closed, as a fresh env starts, and the
        hand drawn as for the evaluation goals (`experiments.evaluate --goals reach`)."""
        qpos, ctrl, _ = self.sample_goal_configuration(rng, jnp.zeros((), jnp.float32))
        return self.goal_from_data(self.data_from_configuration(qpos, ctrl))

    def configuration_is_valid(self, qpos: jax.Array) -> jax.Array:
        """[] bool: the hand sphere wholly in front of the door's plane (robot side, at least
        GOAL_CLEARANCE from it, so a straight move between two such states never sweeps the
        panel) and no contact deeper than PENETRATION_TOLERANCE."""
        in_front = door_frame_coordinates(qpos[:2], qpos[3])[1] >= GOAL_CLEARANCE
        data = self.data_from_configuration(qpos, qpos[:3])
        return in_front & (jnp.min(data._impl.contact.dist) >= -PENETRATION_TOLERANCE)

    def eval_goal_candidate(self, rng: jax.Array):
        """(qpos, ctrl, valid) of one evaluation-goal candidate (unsettled; see eval_goal_set)."""
        return self.sample_goal_configuration(rng)

    def settle_candidate(self, rng: jax.Array, group) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(qpos, ctrl, valid) of a goal candidate to settle (one group: `group` is unused)."""
        return self.sample_goal_configuration(rng)

    def eval_goal_set(self, rng: jax.Array, num_goals: int) -> base.Goal:
        """Settled, rendered evaluation goals [num_goals] (see make_eval_goal_set)."""
        return base.make_settled_goal_set(self, rng, (num_goals,), self.settle_candidate)


EVAL_GOAL_SEED = 2020


def make_eval_goal_set(env: DoorEnv, num_goals: int = 100, seed: int = EVAL_GOAL_SEED) -> base.Goal:
    """Evaluation goals [num_goals]: reachable (hand, angle) states, angle uniform over
    0..0.83 rad, hand uniform over the free part of its box in front of the door; each
    settled in the simulator (door and hand stay put) and rendered; fixed seed."""
    return env.eval_goal_set(jax.random.PRNGKey(seed), num_goals)


# ----- scripted controller ---------------------------------------------------------------
HOOK_ALONG = 0.18  # where the scripted hand hooks the bar (distance from the hinge)
HOOK_IN_FRONT = 0.04  # hook centre between panel face (0.01) and bar (0.07 inner face)
PULL_IN_FRONT = 0.062  # pulling target: the hook pressing on the bar (inner face at 0.07)
PUSH_IN_FRONT = 0.033  # closing target: hand sphere on the panel face (touching at 0.035)
APPROACH_IN_FRONT = 0.065  # closing approach point
Z_ENGAGE = 0.11  # hook bottom 3 cm above the table, bar at 5..7 cm
Z_CLEAR = 0.19  # hook bottom 11 cm: clears the bar
MAX_ANGLE_STEP = 0.12  # rad the pulling / pushing target leads the door by, at most
SLOW_ANGLE = 0.06  # rad: below this angle error the hand drives the door at reduced speed
ANGLE_GAIN = 0.6  # fraction of the angle error the target leads by (< 1: no overshoot from servo lag)


def scripted_door_action(state: base.GoalEnvState, action_scale: float = 0.02) -> jax.Array:
    """Bring the door to the goal angle, then the hand to the goal position. [3] action, pure.

    Stateless, from (hand, angle, goal): door too closed -> hook engaged (between panel and
    bar, low) ? pull along the door's arc : go above the hook point, then lower the hook;
    door too open -> raise the hook, go in front of the panel above the bar and push the
    panel along its arc; angle within 0.01 rad -> release the bar, move above the goal hand
    position (rising first) and lower onto it. Pulling and pushing targets lead the door by
    ANGLE_GAIN of the remaining error and the hand slows down within SLOW_ANGLE of the
    goal, so neither the servo's lag nor the door's momentum overshoots."""
    hand, angle = state.sim_state[:3], state.sim_state[3]
    goal_hand, goal_angle = state.goal.sim_state[:3], state.goal.sim_state[3]
    angle_error = goal_angle - angle
    along, in_front = door_frame_coordinates(hand[:2], angle)
    hook_in_gap = ((in_front > 0.015) & (in_front < 0.072)
                   & (along > BAR_SPAN[0] + 0.01) & (along < BAR_SPAN[1] - 0.01))
    engaged = hook_in_gap & (hand[2] < Z_ENGAGE + 0.02)
    low = hand[2] < Z_CLEAR - 0.015

    def at(xy, z):
        return jnp.concatenate([xy, jnp.array([z])])

    def rise_then(target):
        """Go up first when low and far (in xy) from the target, so the hook clears the bar."""
        far = jnp.linalg.norm(hand[:2] - target[:2]) > 0.015
        return jnp.where(low & far, at(hand[:2], Z_CLEAR), target)

    # Opening: hook the bar and pull along the arc.
    hook_point = door_point(angle, HOOK_ALONG, HOOK_IN_FRONT)
    above_hook = jnp.linalg.norm(hand[:2] - hook_point) < 0.012
    # Targets use the hand's own distance along the panel, so the arc it follows is the bar's.
    hand_along = jnp.clip(along, BAR_SPAN[0] + 0.015, BAR_SPAN[1] - 0.015)
    pull_angle = angle + jnp.minimum(ANGLE_GAIN * angle_error, MAX_ANGLE_STEP)
    pull_target = at(door_point(pull_angle, hand_along, PULL_IN_FRONT), Z_ENGAGE)
    approach_hook = jnp.where(above_hook, at(hook_point, Z_ENGAGE), rise_then(at(hook_point, Z_CLEAR)))
    open_target = jnp.where(engaged, pull_target, approach_hook)

    # Closing: push the panel face with the hand sphere, above the bar.
    approach_point = door_point(angle, HOOK_ALONG, APPROACH_IN_FRONT)
    in_push_position = ((~low) & (jnp.abs(along - HOOK_ALONG) < 0.03)
                        & (in_front > PUSH_IN_FRONT - 0.01) & (in_front < APPROACH_IN_FRONT + 0.01))
    push_angle = angle + jnp.maximum(ANGLE_GAIN * angle_error, -MAX_ANGLE_STEP)
    push_target = at(door_point(push_angle, hand_along, PUSH_IN_FRONT), Z_CLEAR)
    close_target = jnp.where(in_push_position, push_target,
                             jnp.where(hook_in_gap & low, at(hand[:2], Z_CLEAR), rise_then(at(approach_point, Z_CLEAR))))

    # Done with the door: release the bar (hook back to mid-gap), raise the hook out of the
    # gap, go above the goal hand position and lower onto it. Goal hands lie >= GOAL_CLEARANCE
    # in front of the door plane, the engaged hook >= 0.04: the straight way never touches it.
    release_target = at(door_point(angle, hand_along, HOOK_IN_FRONT), hand[2])
    pressing_bar = engaged & (in_front > HOOK_IN_FRONT + 0.01)
    goal_target = rise_then(jnp.where(jnp.linalg.norm(hand[:2] - goal_hand[:2]) < 0.01, goal_hand,
                                      at(goal_hand[:2], jnp.maximum(goal_hand[2], Z_CLEAR))))
    final_target = jnp.where(pressing_bar, release_target, goal_target)

    moving_door = jnp.abs(angle_error) > 0.01
    target = jnp.where(angle_error > 0.01, open_target, jnp.where(angle_error < -0.01, close_target, final_target))
    action = scene.proportional_action(hand, jnp.clip(target, HAND_LOW, HAND_HIGH), action_scale)
    # Slow down while the hook or hand drives the door close to its goal angle.
    slow = jnp.where(moving_door & (engaged | in_push_position),
                     jnp.clip(jnp.abs(angle_error) / SLOW_ANGLE, 0.3, 1.0), 1.0)
    return action * slow
