"""Tests of the MJX goal-reaching tasks (envs_mjx/pusher.py, door.py, pickup.py, base.py).

CPU-sized: 8 envs, short horizons. Every task compiles ONE batched rollout (auto-reset
wrapper, scripted controller on some envs, out-of-range random actions on the others,
rendering on) and one evaluation-goal-set program; the tests assert on their outputs.
"""

import dataclasses
import functools
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

from envs_mjx import base, brax_compat, door, pickup, pusher

NUM_ENVS = 8
NUM_SCRIPTED = 6  # envs 0..5 follow the scripted controller, 6..7 take random actions in [-5, 5]
RANDOM_ACTION_RANGE = 5.0


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    module: object
    make_env: callable
    scripted: callable
    hand_low: np.ndarray
    hand_high: np.ndarray
    hand_dims: tuple  # sim_state indices of the hand coordinates the box limits
    episode_length: int
    num_steps: int


TASKS = {
    "pusher": Task("pusher", pusher, lambda: pusher.PusherEnv(pusher.PusherConfig(episode_length=50)),
                   pusher.scripted_pusher_action, pusher.HAND_LOW, pusher.HAND_HIGH, (0, 1), 50, 58),
    "door": Task("door", door, lambda: door.DoorEnv(door.DoorConfig(episode_length=45)),
                 door.scripted_door_action, door.HAND_LOW, door.HAND_HIGH, (0, 1, 2), 45, 90),
    "pickup": Task("pickup", pickup, lambda: pickup.PickupEnv(pickup.PickupConfig(episode_length=45)),
                   pickup.scripted_pickup_action, pickup.HAND_LOW, pickup.HAND_HIGH, (1, 2), 45, 52),
}


def make_rollout(env: base.GoalEnv, scripted, num_steps: int):
    """jitted (keys [E, 2], random_actions [T, E, A], use_scripted [E]) -> (final state, trace)."""
    wrapped = brax_compat.GoalAutoResetWrapper(brax_training.VmapWrapper(brax_compat.BraxGoalEnv(env)))

    def rollout(keys, random_actions, use_scripted):
        state = wrapped.reset(keys)

        def one_step(state, random_action):
            action = jnp.where(use_scripted[:, None], jax.vmap(scripted)(state), random_action)
            next_state = wrapped.step(state, action)
            trace = dict(action=action, ctrl=next_state.pipeline_state.ctrl, sim_state=next_state.sim_state,
                         goal=next_state.goal.sim_state, image=next_state.image, done=next_state.done,
                         episode_id=next_state.episode_id, step_count=next_state.step_count,
                         metrics=next_state.metrics, reward=next_state.reward)
            return next_state, trace

        final, trace = jax.lax.scan(one_step, state, random_actions)
        return state, final, trace

    # Optimisation level 0 halves XLA's CPU compile time; these rollouts then run in ~2 s.
    return jax.jit(rollout, compiler_options={"xla_backend_optimization_level": "0"})


@functools.cache
def task_run(name: str):
    """Runs the task's rollout three times: keys A, keys A again, keys B."""
    task = TASKS[name]
    env = task.make_env()
    rollout = make_rollout(env, task.scripted, task.num_steps)
    keys_a = jax.random.split(jax.random.PRNGKey(0), NUM_ENVS)
    keys_b = jax.random.split(jax.random.PRNGKey(1), NUM_ENVS)
    random_actions = jax.random.uniform(jax.random.PRNGKey(2), (task.num_steps, NUM_ENVS, env.action_size),
                                        minval=-RANDOM_ACTION_RANGE, maxval=RANDOM_ACTION_RANGE)
    use_scripted = jnp.arange(NUM_ENVS) < NUM_SCRIPTED
    run_a = jax.device_get(rollout(keys_a, random_actions, use_scripted))
    run_a_again = jax.device_get(rollout(keys_a, random_actions, use_scripted))
    run_b = jax.device_get(rollout(keys_b, random_actions, use_scripted))
    return env, run_a, run_a_again, run_b


@functools.cache
def eval_goals(name: str, num_goals: int = 8):
    task = TASKS[name]
    env = task.make_env()
    return env, task.module.make_eval_goal_set(env, num_goals)


def boundary_index(task: Task) -> int:
    """Trace index of the step that ends the first episode (done = 1)."""
    return task.episode_length - 1


# ----- configuration -----------------------------------------------------------------------
@pytest.mark.parametrize("field, value, message", [
    ("episode_length", 0, "episode_length=0"),
    ("physics_timestep_s", 0.03, "must be an integer"),
    ("observation", "pixels", "observation='pixels'"),
    ("action_scale_m", -0.02, "action_scale_m=-0.02"),
    ("solver_iterations", 0, r"solver_iterations=0: need an int in \[1, 100\]"),
    ("line_search_iterations", 4.0, r"line_search_iterations=4.0: need an int"),
])
def test_config_validation_names_field_and_value(field, value, message):
    with pytest.raises(ValueError, match=message):
        pusher.PusherConfig(**{field: value})


def test_solver_limits_reach_the_model():
    env = pusher.PusherEnv(pusher.PusherConfig(solver_iterations=7, line_search_iterations=3))
    assert (env.mj_model.opt.iterations, env.mj_model.opt.ls_iterations) == (7, 3)
    assert (env.mjx_model.opt.iterations, env.mjx_model.opt.ls_iterations) == (7, 3)
    default = pusher.PusherEnv()
    assert (default.mj_model.opt.iterations, default.mj_model.opt.ls_iterations) == (4, 4)


# ----- shapes, dtypes, determinism ---------------------------------------------------------
def test_state_observation_mode():
    env = pusher.PusherEnv(pusher.PusherConfig(observation="state", render_images=False))
    assert env.observation_size == 2 * env.sim_state_size  # traced with jax.eval_shape, no compile
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert state.obs.dtype == jnp.float32 and state.image.shape == (48, 48, 3)



@pytest.mark.parametrize("name", [pytest.param(name, marks=() if name == "pusher" else pytest.mark.slow)
                                  for name in TASKS])
def test_vmapped_shapes_and_dtypes(name):
    env, (start, final, trace), _, _ = task_run(name)
    task = TASKS[name]
    size = env.sim_state_size
    assert start.image.shape == (NUM_ENVS, 48, 48, 3) and start.image.dtype == np.uint8
    assert start.obs.shape == (NUM_ENVS, 48, 48, 3) and start.obs.dtype == np.uint8
    assert final.sim_state.shape == (NUM_ENVS, size) and final.sim_state.dtype == np.float32
    assert final.goal.sim_state.shape == (NUM_ENVS, size) and final.goal.image.shape == (NUM_ENVS, 48, 48, 3)
    assert final.goal.image.dtype == np.uint8
    assert final.reward.shape == (NUM_ENVS,) and final.reward.dtype == np.float32
    assert final.done.shape == (NUM_ENVS,) and final.done.dtype == np.float32
    assert final.step_count.dtype == np.int32 and final.episode_id.dtype == np.int32
    assert trace["image"].shape == (task.num_steps, NUM_ENVS, 48, 48, 3)
    assert env.action_size == trace["action"].shape[-1]
    assert all(np.asarray(value).shape == (NUM_ENVS,) for value in final.metrics.values())


@pytest.mark.parametrize("name", [pytest.param(name, marks=() if name == "pusher" else pytest.mark.slow) for name in TASKS])
def test_deterministic_under_fixed_key(name):
    _, run_a, run_a_again, run_b = task_run(name)
    leaves_a, leaves_again = jax.tree.leaves(run_a), jax.tree.leaves(run_a_again)
    assert len(leaves_a) == len(leaves_again)
    for leaf_a, leaf_again in zip(leaves_a, leaves_again):
        np.testing.assert_array_equal(leaf_a, leaf_again)
    # Another key gives other goals.
    assert not np.allclose(run_a[0].goal.sim_state, run_b[0].goal.sim_state)


# ----- actions and the hand box ------------------------------------------------------------
@pytest.mark.parametrize("name", [pytest.param(name, marks=() if name == "pusher" else pytest.mark.slow) for name in TASKS])
def test_actions_clipped_to_unit_box(name):
    """ctrl_t = clip(ctrl_{t-1} + 0.02 * clip(action, -1, 1), hand box): recomputed in numpy
    for the envs fed actions in [-5, 5], and never more than 2 cm per step."""
    env, (start, _, trace), _, _ = task_run(name)
    task = TASKS[name]
    hand_ctrl = slice(0, len(task.hand_dims))
    ctrl = np.concatenate([start.pipeline_state.ctrl[None], trace["ctrl"]])  # [T + 1, E, nu]
    actions = trace["action"]
    same_episode = trace["episode_id"] == np.concatenate([start.episode_id[None], trace["episode_id"][:-1]])
    random_envs = slice(NUM_SCRIPTED, NUM_ENVS)
    assert np.abs(actions[:, random_envs]).max() > 2.0  # the test does feed out-of-range actions
    expected = np.clip(ctrl[:-1, :, hand_ctrl] + env.config.action_scale_m * np.clip(actions[..., hand_ctrl], -1, 1),
                       task.hand_low, task.hand_high)
    mask = same_episode[:, random_envs]
    np.testing.assert_allclose(ctrl[1:, random_envs, hand_ctrl][mask], expected[:, random_envs][mask], atol=1e-6)
    assert np.abs(np.diff(ctrl[..., hand_ctrl], axis=0))[same_episode].max() <= env.config.action_scale_m + 1e-6
    if name == "pickup":  # the gripper command is absolute: closure = (clip(a) + 1) / 2 * travel
        closure = (np.clip(actions[..., 2], -1, 1) + 1) / 2 * pickup.FINGER_TRAVEL
        np.testing.assert_allclose(trace["ctrl"][..., 2][same_episode], closure[same_episode], atol=1e-6)


@pytest.mark.parametrize("name", [pytest.param(name, marks=() if name == "pusher" else pytest.mark.slow) for name in TASKS])
def test_hand_confined_to_its_box(name):
    _, (_, _, trace), _, _ = task_run(name)
    task = TASKS[name]
    hand = trace["sim_state"][..., list(task.hand_dims)]
    tolerance = 0.002  # soft joint limits
    assert np.all(hand >= task.hand_low - tolerance), hand.min(axis=(0, 1))
    assert np.all(hand <= task.hand_high + tolerance), hand.max(axis=(0, 1))
    hand_ctrl = trace["ctrl"][..., : len(task.hand_dims)]
    assert np.all(hand_ctrl >= task.hand_low) and np.all(hand_ctrl <= task.hand_high)
    # The random envs do push against the box walls.
    random_hand = hand[:, NUM_SCRIPTED:]
    assert np.any(np.isclose(random_hand, task.hand_low, atol=0.003) | np.isclose(random_hand, task.hand_high, atol=0.003))


# ----- episodes and goals ------------------------------------------------------------------
@pytest.mark.parametrize("name", [pytest.param(name, marks=() if name == "pusher" else pytest.mark.slow) for name in TASKS])
def test_goal_resampled_on_every_reset(name):
    _, (start, _, trace), _, _ = task_run(name)
    task = TASKS[name]
    end = boundary_index(task)
    assert np.all(trace["done"][end] == 1) and np.all(trace["done"][:end] == 0)
    np.testing.assert_array_equal(trace["episode_id"][end], start.episode_id + 1)
    np.testing.assert_array_equal(trace["step_count"][end], 0)
    # Constant within the episode, new at the reset, different across envs.
    np.testing.assert_array_equal(trace["goal"][end - 1], start.goal.sim_state)
    assert np.all(np.linalg.norm(trace["goal"][end] - trace["goal"][end - 1], axis=-1) > 1e-4)
    assert np.all(np.linalg.norm(trace["goal"][end, 1:] - trace["goal"][end, :1], axis=-1) > 1e-4)
    # The goal image is the rendering of that goal: it changes with the goal too.
    assert np.any(start.goal.image[0] != start.goal.image[1])


START_STATES = {"pusher": np.concatenate([pusher.HAND_START, pusher.PUCK_START]),
                "pickup": np.array([0.0, *pickup.HAND_START, 0.0, *pickup.CUBE_START])}


@pytest.mark.parametrize("name", ["pusher", pytest.param("pickup", marks=pytest.mark.slow)])
def test_resetting_tasks_start_every_episode_at_the_start_state(name):
    _, (start, _, trace), _, _ = task_run(name)
    start_state = np.broadcast_to(START_STATES[name], start.sim_state.shape)
    np.testing.assert_allclose(start.sim_state, start_state, atol=1e-6)
    np.testing.assert_allclose(trace["sim_state"][boundary_index(TASKS[name])], start_state, atol=1e-6)


@pytest.mark.slow
def test_door_is_reset_free():
    """At the episode boundary hand and door stay where they are; only the goal changes."""
    _, (start, _, trace), _, _ = task_run("door")
    end = boundary_index(TASKS["door"])
    before, at_reset, after = trace["sim_state"][end - 1], trace["sim_state"][end], trace["sim_state"][end + 1]
    # The state returned at the reset is the physics state of that step, not the start state...
    assert np.all(np.abs(at_reset - before).max(axis=-1) < 0.05)
    assert np.all(np.abs(after - at_reset).max(axis=-1) < 0.05)
    scripted = slice(0, NUM_SCRIPTED)
    start_state = np.concatenate([door.HAND_START, [0.0]])
    assert np.all(np.abs(at_reset[scripted] - start_state).max(axis=-1) > 0.02)  # ...far from the start
    # ...and the actuator targets are kept as well (no jump of the hand target).
    hand_target_jump = np.abs(trace["ctrl"][end] - trace["ctrl"][end - 1]).max()
    assert hand_target_jump <= 0.02 + 1e-6


# ----- solvability: the scripted controllers -----------------------------------------------
def _final_metrics(name, episode):
    """Metrics at the last step of episode 0 or 1 for the scripted envs."""
    _, (start, _, trace), _, _ = task_run(name)
    task = TASKS[name]
    index = boundary_index(task) if episode == 0 else 2 * task.episode_length - 1
    return start, {key: value[index, :NUM_SCRIPTED] for key, value in trace["metrics"].items()}


def test_scripted_pusher_pushes_puck_to_goal():
    start, final = _final_metrics("pusher", 0)
    initial = start.metrics["puck_distance"][:NUM_SCRIPTED]
    assert initial.mean() > 0.05
    assert final["puck_distance"].mean() < 0.02, final["puck_distance"]
    assert final["success"].mean() >= 4 / 6, final
    assert np.median(final["hand_distance"]) < 0.02, final["hand_distance"]


@pytest.mark.slow
def test_scripted_door_hooks_and_reaches_angle_in_both_episodes():
    start, first = _final_metrics("door", 0)
    _, second = _final_metrics("door", 1)  # starts wherever episode 0 left the door
    assert start.metrics["angle_difference"][:NUM_SCRIPTED].mean() > 0.1
    for final in (first, second):
        assert final["angle_difference"].mean() < door.SUCCESS_THRESHOLD, final["angle_difference"]
        assert final["success"].mean() >= 5 / 6, final
        assert np.median(final["hand_distance"]) < 0.02, final["hand_distance"]
    _, (_, _, trace), _, _ = task_run("door")
    assert trace["sim_state"][:, :NUM_SCRIPTED, 3].max() > 0.4  # it really opened the door


@pytest.mark.slow
def test_scripted_pickup_grasps_and_lifts_cube():
    start, final = _final_metrics("pickup", 0)
    _, (_, _, trace), _, _ = task_run("pickup")
    goal_in_air = start.goal.sim_state[:NUM_SCRIPTED, 5] > pickup.LIFT_THRESHOLD
    assert goal_in_air.sum() >= 2
    assert final["object_distance"].mean() < 0.02, final["object_distance"]
    # Every env whose goal is in the air lifted the cube (a real grasp: gravity is on).
    np.testing.assert_array_equal(final["episode_pickup"][goal_in_air], 1.0)
    np.testing.assert_array_equal(final["object_lifted"][goal_in_air], 1.0)
    assert final["success"].mean() >= 4 / 6, final


# ----- images ------------------------------------------------------------------------------
def _colour_pixels(images, colour):
    """Count [..] of pixels per image whose hue matches a scene colour (lighting only scales)."""
    r, g, b = (images[..., k].astype(np.int32) for k in range(3))
    if colour == "blue":  # hand
        mask = (b > 90) & (b > 2 * r) & (b > g + 20)
    elif colour == "red":  # puck, cube sphere
        mask = (r > 90) & (r > 3 * b) & (r > 2 * g)
    else:  # yellow: door
        mask = (r > 90) & (g > 0.6 * r) & (b < 0.4 * r)
    return mask.sum(axis=(-1, -2))


@pytest.mark.parametrize("name, object_colour, min_object_pixels", [
    ("pusher", "red", 12), pytest.param("door", "yellow", 80, marks=pytest.mark.slow),
    pytest.param("pickup", "red", 12, marks=pytest.mark.slow)])
def test_hand_and_object_visible_in_every_frame(name, object_colour, min_object_pixels):
    _, (start, _, trace), _, _ = task_run(name)
    images = np.concatenate([trace["image"].reshape(-1, 48, 48, 3), start.goal.image])
    assert _colour_pixels(images, "blue").min() >= 6
    assert _colour_pixels(images, object_colour).min() >= min_object_pixels
    # Frames follow the state: a moving hand changes the image.
    assert np.any(trace["image"][0, NUM_SCRIPTED] != trace["image"][5, NUM_SCRIPTED])


# ----- evaluation goal sets ----------------------------------------------------------------
@pytest.mark.slow
def test_door_eval_goals_cover_angles_and_are_reachable():
    env, goals = eval_goals("door")
    state = np.asarray(goals.sim_state)
    assert np.all((state[:, 3] >= -1e-3) & (state[:, 3] <= door.ANGLE_RANGE[1] + 1e-3))
    assert state[:, 3].max() - state[:, 3].min() > 0.4
    assert np.all((state[:, :3] >= door.HAND_LOW - 0.002) & (state[:, :3] <= door.HAND_HIGH + 0.002))
    in_front = np.array([door.door_frame_coordinates(s[:2], s[3])[1] for s in state])
    assert np.all(in_front > 0)


@pytest.mark.slow
def test_pickup_eval_goals_three_quarters_held_in_the_air():
    env, goals = eval_goals("pickup")
    state = np.asarray(goals.sim_state)
    in_air = state[:, 5] > pickup.LIFT_THRESHOLD
    assert in_air.sum() == 6  # round(0.75 * 8)
    # Held: the cube sits in the grip (just below the hand), after settling with gravity on.
    grip_offset = state[in_air, 2] - state[in_air, 5]
    np.testing.assert_allclose(grip_offset, pickup.GRASP_OFFSET, atol=0.004)
    np.testing.assert_allclose(state[in_air, 1], state[in_air, 4], atol=0.003)
    np.testing.assert_allclose(state[~in_air, 5], pickup.CUBE_HALF, atol=0.002)


def test_goal_set_source_draws_only_and_every_goal_of_the_set():
    goals = base.Goal(sim_state=jnp.arange(12.0).reshape(4, 3), image=jnp.arange(4, dtype=jnp.uint8)[:, None, None, None]
                      * jnp.ones((4, 2, 2, 3), jnp.uint8))
    drawn = jax.vmap(base.goal_set_source(goals))(jax.random.split(jax.random.PRNGKey(3), 64))
    index = np.asarray(drawn.sim_state)[:, 0] / 3.0
    np.testing.assert_array_equal(np.asarray(drawn.sim_state), np.asarray(goals.sim_state)[index.astype(int)])
    np.testing.assert_array_equal(np.asarray(drawn.image)[:, 0, 0, 0], index.astype(int))  # image goes with its state
    assert set(index.astype(int).tolist()) == {0, 1, 2, 3}


# ----- brax compatibility ------------------------------------------------------------------
@pytest.mark.slow
def test_brax_ppo_runs_on_pusher_state_observations():
    """A short brax.training.agents.ppo run (3,200 steps, ~1 min on CPU) completes through
    wrap_for_brax_training and reports finite eval rewards."""
    from experiments.diagnostics import brax_sanity

    result = brax_sanity.run(num_timesteps=3200, num_envs=8)
    reward = result["final_metrics"]["eval/episode_reward"]
    assert np.isfinite(reward) and reward < 0.0  # rewards are negative distances
    assert len(result["progress"]) == 2


def test_envs_and_learner_do_not_import_brax():
    """brax is an adapter (envs_mjx.brax_compat), not a requirement of the envs or the learner."""
    code = ("import sys\nimport envs_mjx, envs_mjx.door, envs_mjx.pusher, envs_mjx.pickup, envs_mjx.pointmass_env\n"
            "import skewfit_jax.learner\nprint('BRAX', 'brax' in sys.modules)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "BRAX False" in result.stdout, result.stdout[-500:] + result.stderr[-2000:]


def test_brax_adapter_is_a_brax_env_with_the_goal_envs_sizes():
    from brax.envs import base as brax_base

    env = pusher.PusherEnv(pusher.PusherConfig(observation="state", render_images=False))
    adapted = brax_compat.BraxGoalEnv(env)
    assert isinstance(adapted, brax_base.Env) and not isinstance(env, brax_base.Env)
    assert adapted.observation_size == env.observation_size == 2 * env.sim_state_size
    assert adapted.action_size == env.action_size and adapted.goal_source == env.goal_source
    with pytest.raises(ValueError, match="need an envs_mjx.base.GoalEnv"):
        brax_compat.BraxGoalEnv(object())
    with pytest.raises(ValueError, match="need a BraxGoalEnv underneath"):
        brax_compat.GoalAutoResetWrapper(brax_training.VmapWrapper(env))


def test_wrap_for_brax_training_validates_arguments():
    env = pusher.PusherEnv(pusher.PusherConfig(observation="state", render_images=False))
    with pytest.raises(ValueError, match="episode_length=10"):
        brax_compat.wrap_for_brax_training(env, episode_length=10)
    with pytest.raises(ValueError, match="action_repeat=2"):
        brax_compat.wrap_for_brax_training(env, episode_length=50, action_repeat=2)


@pytest.mark.slow
def test_door_arm_changes_the_images_and_not_the_physics():
    """draw_arm: the same states step for step under the same actions, different frames, and
    every 2 cm move of the hand (x, y, z) changes more pixels than without the arm."""
    from envs_mjx import door

    plain, with_arm = door.DoorEnv(), door.DoorEnv(door.DoorConfig(draw_arm=True))
    actions = jax.random.uniform(jax.random.PRNGKey(3), (12, 3), minval=-1.0, maxval=1.0)

    def roll(env):
        def step(state, action):
            state = env.step(state, action)
            return state, (state.sim_state, state.image)
        return jax.lax.scan(step, env.reset(jax.random.PRNGKey(0)), actions)[1]

    plain_states, plain_images = jax.jit(lambda: roll(plain))()
    arm_states, arm_images = jax.jit(lambda: roll(with_arm))()
    # The same physics: two programs (one draws the arm), so to float32 rounding.
    np.testing.assert_allclose(np.asarray(plain_states), np.asarray(arm_states), rtol=1e-6, atol=1e-7)
    assert np.all(np.any(np.asarray(plain_images) != np.asarray(arm_images), axis=(1, 2, 3)))

    goals = plain.eval_goal_set(jax.random.PRNGKey(0), 16)
    qpos = np.asarray(goals.sim_state)
    for axis in range(3):
        moved = qpos.copy()
        moved[:, axis] = np.clip(moved[:, axis] + 0.02, door.HAND_LOW[axis], door.HAND_HIGH[axis])
        changed = {}
        for name, env in (("plain", plain), ("arm", with_arm)):
            frames = jax.jit(jax.vmap(lambda q, env=env: env.render(env.data_from_configuration(q, q[:3]))))
            difference = np.abs(np.asarray(frames(jnp.asarray(moved)), int) - np.asarray(frames(jnp.asarray(qpos)), int))
            changed[name] = (difference.sum(-1) > 30).sum(axis=(1, 2)).mean()
        assert changed["arm"] > 1.3 * changed["plain"], (axis, changed)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["door", "pusher"])
def test_line_search_limit_4_gives_the_states_of_8(name):
    """The default line-search limit (4) against MuJoCo's usual 8 on random-action
    rollouts: the same states to float rounding; a limit of 2 visibly differs, so the
    comparison can fail."""
    task = TASKS[name]
    config = task.make_env().config
    actions = jax.random.uniform(jax.random.PRNGKey(5), (4, 40, task.make_env().action_size), minval=-1.0, maxval=1.0)

    def states(limit):
        env = type(task.make_env())(dataclasses.replace(config, line_search_iterations=limit))

        def roll(key, episode_actions):
            def step(state, action):
                state = env.step(state, action)
                return state, state.sim_state
            return jax.lax.scan(step, env.reset(key), episode_actions)[1]
        return np.asarray(jax.jit(jax.vmap(roll))(jax.random.split(jax.random.PRNGKey(0), 4), actions))

    reference = states(8)
    np.testing.assert_allclose(states(4), reference, atol=1e-4)
    assert np.abs(states(2) - reference).max() > 1e-3
