"""Visual Pusher (paper appendix D; docs/settings.md, 'Environments'): push a puck across a table to a goal.

Scene: a table plane; the hand is a vertical capsule (radius 2 cm) at fixed height on two
position-controlled slide joints (x, y) limited to the hand box; the puck is a sphere
(radius 3 cm, seen from above as a disc) on two slide joints (x, y) with sliding friction
(frictionloss) and damping, limited to the puck goal box (a rimmed tray). Only the
hand-puck contact pair exists; gravity is off (nothing here moves vertically).

  action      [2] float32 in [-1, 1]: hand target (dx, dy) = 0.02 m * action per 0.1 s step
  sim_state   [4] float32: hand xy, puck xy
  hand box    x -0.1..0.1, y 0.55..0.65      puck box  x -0.15..0.15, y 0.5..0.7
  reset       hand (0, 0.55), puck (0, 0.6)
  metrics     puck_distance, hand_distance, hand_and_puck_distance, success
              (hand_and_puck_distance < 0.06)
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

HAND_LOW = np.array([-0.1, 0.55], np.float32)
HAND_HIGH = np.array([0.1, 0.65], np.float32)
PUCK_LOW = np.array([-0.15, 0.5], np.float32)
PUCK_HIGH = np.array([0.15, 0.7], np.float32)
HAND_START = np.array([0.0, 0.55], np.float32)
PUCK_START = np.array([0.0, 0.6], np.float32)
HAND_RADIUS = 0.02
PUCK_RADIUS = 0.03
CONTACT_DISTANCE = HAND_RADIUS + PUCK_RADIUS  # hand-puck centre distance when touching
HAND_HEIGHT = 0.04
SUCCESS_THRESHOLD = 0.06  # on hand_distance + puck_distance (docs/settings.md, 'Evaluation')
GOAL_CANDIDATES = 16  # rejection-sampling candidates per goal (hand overlapping the puck)

PUSHER_CAMERA = Camera(pos=(0.0, 0.6, 0.47), lookat=(0.0, 0.6, 0.0), up=(0.0, 1.0, 0.0), fovy_deg=45.0)


@dataclasses.dataclass(frozen=True)
class PusherConfig(base.EnvConfig):
    episode_length: int = 50
    control_period_s: float = 0.1
    physics_timestep_s: float = 0.02
    camera: Camera = PUSHER_CAMERA


def pusher_xml(timestep: float) -> str:
    table_half = (PUCK_HIGH - PUCK_LOW) / 2 + PUCK_RADIUS
    table_centre = (PUCK_HIGH + PUCK_LOW) / 2
    return f"""
<mujoco model="skewfit_pusher">
  {scene.option_xml(timestep, gravity=False)}
  <worldbody>
    <geom name="table" type="plane" pos="{table_centre[0]} {table_centre[1]} 0"
          size="{table_half[0]} {table_half[1]} 0.01" rgba="{scene.TABLE_RGBA}" contype="0" conaffinity="0"/>
    <body name="hand_x" pos="0 0 {HAND_HEIGHT}">
      <joint name="hand_x" type="slide" axis="1 0 0" limited="true" range="{HAND_LOW[0]} {HAND_HIGH[0]}"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="1e-3 1e-3 1e-3"/>
      <body name="hand">
        <joint name="hand_y" type="slide" axis="0 1 0" limited="true" range="{HAND_LOW[1]} {HAND_HIGH[1]}"/>
        <geom name="hand" type="capsule" size="{HAND_RADIUS} 0.02" mass="0.5" rgba="{scene.HAND_RGBA}"
              contype="1" conaffinity="0" friction="0.5 0.005 0.0001"/>
      </body>
    </body>
    <body name="puck" pos="0 0 {PUCK_RADIUS}">
      <joint name="puck_x" type="slide" axis="1 0 0" limited="true" range="{PUCK_LOW[0]} {PUCK_HIGH[0]}"
             damping="5" frictionloss="0.3"/>
      <joint name="puck_y" type="slide" axis="0 1 0" limited="true" range="{PUCK_LOW[1]} {PUCK_HIGH[1]}"
             damping="5" frictionloss="0.3"/>
      <geom name="puck" type="sphere" size="{PUCK_RADIUS}" mass="0.1" rgba="{scene.OBJECT_RGBA}"
            contype="0" conaffinity="1" friction="0.5 0.005 0.0001"/>
    </body>
  </worldbody>
  <actuator>
    <position name="hand_x" joint="hand_x" kp="1500" dampratio="1" ctrlrange="{HAND_LOW[0]} {HAND_HIGH[0]}"
              forcelimited="true" forcerange="-40 40"/>
    <position name="hand_y" joint="hand_y" kp="1500" dampratio="1" ctrlrange="{HAND_LOW[1]} {HAND_HIGH[1]}"
              forcelimited="true" forcerange="-40 40"/>
  </actuator>
</mujoco>"""


def pusher_metrics(sim_state: jax.Array, goal_sim_state: jax.Array) -> dict[str, jax.Array]:
    """Distances (metres) of hand and puck to their goal positions, [4] states -> [] each."""
    hand_distance = jnp.linalg.norm(sim_state[:2] - goal_sim_state[:2])
    puck_distance = jnp.linalg.norm(sim_state[2:4] - goal_sim_state[2:4])
    both = hand_distance + puck_distance
    return dict(puck_distance=puck_distance, hand_distance=hand_distance, hand_and_puck_distance=both,
                success=(both < SUCCESS_THRESHOLD).astype(jnp.float32))


def sample_hand_puck(rng: jax.Array, candidates: int = GOAL_CANDIDATES) -> tuple[jax.Array, jax.Array]:
    """Hand uniform in its box and puck uniform in its box, not overlapping.

    Returns (hand_puck [4], valid []): the first of `candidates` independent draws whose
    centres are >= CONTACT_DISTANCE + 2 mm apart; valid is False only if none is (the
    overlap probability per draw is < 0.15, so with 16 draws < 1e-13)."""
    hand_key, puck_key = jax.random.split(rng)
    hands = jax.random.uniform(hand_key, (candidates, 2), minval=HAND_LOW, maxval=HAND_HIGH)
    pucks = jax.random.uniform(puck_key, (candidates, 2), minval=PUCK_LOW, maxval=PUCK_HIGH)
    valid = jnp.linalg.norm(hands - pucks, axis=-1) >= CONTACT_DISTANCE + 0.002
    index = base.first_valid(valid)
    return jnp.concatenate([hands[index], pucks[index]]), valid[index]


class PusherEnv(base.GoalEnv):
    """Visual Pusher. qpos = [hand_x, hand_y, puck_x, puck_y], ctrl = hand target [x, y]."""

    reset_free = False
    sim_state_size = 4
    action_dim = 2

    def __init__(self, config: PusherConfig = PusherConfig(), goal_source: base.GoalSource | None = None):
        if not isinstance(config, PusherConfig):
            raise ValueError(f"config={config!r}: need a PusherConfig")
        super().__init__(config, goal_source)

    def scene_xml(self) -> str:
        return pusher_xml(self.config.physics_timestep_s)

    def initial_qpos_ctrl(self):
        return np.concatenate([HAND_START, PUCK_START]), HAND_START.copy()

    def action_to_ctrl(self, ctrl: jax.Array, action: jax.Array) -> jax.Array:
        return base.move_target(ctrl, action, self.config.action_scale_m, HAND_LOW, HAND_HIGH)

    def sim_state_of(self, data: mjx.Data) -> jax.Array:
        return data.qpos[:4].astype(jnp.float32)

    def task_metrics(self, sim_state, goal_sim_state, prev_metrics, step_count):
        return pusher_metrics(sim_state, goal_sim_state)

    def reward_of(self, metrics: Mapping[str, jax.Array]) -> jax.Array:
        return -metrics["hand_and_puck_distance"]

    def sample_goal_configuration(self, rng: jax.Array):
        hand_puck, valid = sample_hand_puck(rng)
        return hand_puck, hand_puck[:2], valid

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


def make_eval_goal_set(env: PusherEnv, num_goals: int = 100, seed: int = EVAL_GOAL_SEED) -> base.Goal:
    """Evaluation goals [num_goals]: puck uniform in the goal box, hand uniform in its box
    (not overlapping), each settled in the simulator and rendered; fixed seed."""
    return env.eval_goal_set(jax.random.PRNGKey(seed), num_goals)


PUSH_DIRECTIONS = 48  # candidate push directions of the scripted controller


def scripted_pusher_action(state: base.GoalEnvState, action_scale: float = 0.02) -> jax.Array:
    """Push the puck to its goal, then move the hand to its goal. [2] action, pure.

    Stateless. Of PUSH_DIRECTIONS contact points around the puck that the hand can reach
    (inside the hand box), pick the one whose push direction (away from the hand) points
    most towards the goal. Hand at that contact point -> push along that direction to the
    point of the line nearest the goal; else go there, around the puck when the straight
    path would hit it. Puck within 1.2 cm of its goal (or no reachable push direction makes
    progress) -> go to the goal hand position,
    around the puck. Goals whose push direction no reachable contact point gives are
    approached as far as the best direction allows (the hand box is narrower than the
    puck box, so a few corner goals cannot be reached by straight pushes)."""
    hand, puck = state.sim_state[:2], state.sim_state[2:4]
    goal_hand, goal_puck = state.goal.sim_state[:2], state.goal.sim_state[2:4]
    to_goal = goal_puck - puck
    distance = jnp.linalg.norm(to_goal)
    direction = to_goal / jnp.maximum(distance, 1e-6)
    angles = jnp.linspace(0.0, 2.0 * jnp.pi, PUSH_DIRECTIONS, endpoint=False)
    around = jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)  # [P, 2], puck -> contact side
    approach_points = puck + (CONTACT_DISTANCE + 0.006) * around
    reachable = jnp.all((approach_points >= HAND_LOW) & (approach_points <= HAND_HIGH), axis=-1)
    alignment = jnp.where(reachable, -around @ direction, -jnp.inf)
    best = jnp.argmax(alignment)
    push_direction = -around[best]
    approach_point = approach_points[best]
    touch_point = puck - CONTACT_DISTANCE * push_direction
    in_position = jnp.linalg.norm(hand - touch_point) < 0.012
    progress = jnp.maximum(jnp.dot(to_goal, push_direction), 0.0)
    push_target = touch_point + progress * push_direction
    clearance = CONTACT_DISTANCE + 0.006
    approach_target = scene.detour_around(hand, approach_point, puck, clearance)
    retreat_target = scene.detour_around(hand, goal_hand, puck, clearance)
    puck_done = (distance < 0.012) | (progress < 0.004)  # at the goal, or no reachable push helps
    target = jnp.where(puck_done, retreat_target, jnp.where(in_position, push_target, approach_target))
    return scene.proportional_action(hand, jnp.clip(target, HAND_LOW, HAND_HIGH), action_scale)
