"""Envs outside JAX (`envs_mjx.host`): the bridge's callbacks against the driver called directly,
settable and stateful drivers, the fixed-rate loop's timing and dropped frames, Visual Door on
MuJoCo's C simulator against MJX, Gymnasium goal envs (FetchPush's placed goals, FetchReach's and
PointMaze's reached ones, the refusals at construction, Meta-World where installed), and (slow)
the external envs trained end to end."""

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.host.bridge import HostGoalEnv
from envs_mjx.host.control_loop import FixedRateLoop, TooManyDroppedFrames
from envs_mjx.host.interface import FrameDropped, Observation, is_settable


class CounterDriver:
    """A numpy env: position [2] moved by the action; the frame draws the position's cell.
    settable: get_state / set_state of its position (else a stateful driver)."""

    observation_shape, observation_dtype = (4, 4, 3), np.uint8
    action_size, sim_state_size = 2, 2
    metric_names = ("distance", "steps_seen")
    reset_free, control_period_s = False, None
    made = 0

    def __init__(self, settable=True, frame_shape=None):
        CounterDriver.made += 1
        self.position, self.steps = np.zeros(2), 0
        if frame_shape is not None:
            self.observation_shape = frame_shape
        if not settable:
            self.get_state = self.set_state = None

    def observe(self):
        frame = np.zeros((4, 4, 3), np.uint8)
        cell = np.clip((self.position * 2 + 2).astype(int), 0, 3)
        frame[cell[0], cell[1]] = 255
        return Observation(frame=frame, sim_state=self.position.astype(np.float32))

    def reset(self):
        self.position = np.zeros(2)
        return self.observe()

    def begin_episode(self):
        return self.reset()

    def step(self, action):
        self.position = self.position + 0.1 * np.asarray(action, np.float64)
        self.steps += 1
        return self.observe()

    def metrics(self, sim_state, goal_sim_state):
        return {"distance": float(np.linalg.norm(sim_state - goal_sim_state)), "steps_seen": float(self.steps)}

    def goals(self, num_goals, seed):
        states = np.random.default_rng(seed).uniform(-1, 1, (num_goals, 2)).astype(np.float32)
        frames = np.zeros((num_goals, 4, 4, 3), np.uint8)
        return states, frames

    def get_state(self):
        return self.position.copy()

    def set_state(self, state):
        self.position = np.asarray(state, np.float64).copy()

    def close(self):
        pass


def _rollout(env, actions, num_envs=3):
    """jit(vmap) reset then steps; returns the states after each step."""
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    step = jax.jit(jax.vmap(env.step))
    states = []
    for action in actions:
        state = step(state, jnp.asarray(action))
        states.append(state)
    return states


def test_a_settable_driver_steps_as_a_pure_function_of_the_state_in_the_carry():
    env = HostGoalEnv(CounterDriver, episode_length=5, goal_pool_size=4)
    actions = np.random.default_rng(0).uniform(-1, 1, (4, 3, 2)).astype(np.float32)
    states = _rollout(env, actions)
    expected = np.cumsum(0.1 * actions.astype(np.float64), axis=0)  # [T, E, 2]
    for t, state in enumerate(states):
        np.testing.assert_allclose(np.asarray(state.sim_state), expected[t], rtol=0, atol=1e-6)
        held = np.asarray(state.pipeline_state.state).view(np.float64).reshape(3, 2)
        np.testing.assert_array_equal(held, np.float64(held))  # the driver's float64 state, word for word
        np.testing.assert_allclose(held, expected[t], rtol=0, atol=1e-12)
        assert np.asarray(state.step_count).tolist() == [t + 1] * 3
    goal = np.asarray(states[-1].goal.sim_state)
    np.testing.assert_allclose(np.asarray(states[-1].metrics["distance"]),
                               np.linalg.norm(expected[-1].astype(np.float32) - goal, axis=-1), rtol=1e-6)
    # The same state stepped again gives the same next state (a repeated evaluation, a resume).
    again = jax.jit(jax.vmap(env.step))(states[1], jnp.asarray(actions[2]))
    np.testing.assert_array_equal(np.asarray(again.pipeline_state.state), np.asarray(states[2].pipeline_state.state))


def test_each_goal_set_is_recorded_with_its_seed_and_what_the_driver_says_of_it():
    """summary.json's notes.external_env.goal_sets: the pool, then the evaluation set, each with
    its count, its seed and the driver's `last_goals`; the same key gives the same evaluation
    set (what `experiments.evaluate` builds again from a run folder)."""
    class RecordingDriver(CounterDriver):
        def goals(self, num_goals, seed):
            self.last_goals = {"goal_set": "reached", "reset_seeds": [seed + 1, seed + 2]}
            return super().goals(num_goals, seed)

    env = HostGoalEnv(RecordingDriver, episode_length=5, goal_pool_size=4, goal_pool_seed=11)
    goals = env.eval_goal_set(jax.random.PRNGKey(3), 6)
    pool, eval_set = env.goal_records
    assert pool == {"use": "goal_pool", "num_goals": 4, "seed": 11, "goal_set": "reached", "reset_seeds": [12, 13]}
    seed = eval_set["seed"]
    assert eval_set == {"use": "eval_goal_set", "num_goals": 6, "seed": seed, "goal_set": "reached",
                        "reset_seeds": [seed + 1, seed + 2]}
    again = env.eval_goal_set(jax.random.PRNGKey(3), 6)
    np.testing.assert_array_equal(again.sim_state, goals.sim_state)
    assert env.goal_records[2]["seed"] == seed and len(env.goal_records) == 3


def test_a_stateful_driver_gets_one_driver_per_env_slot_and_a_limit_is_said():
    CounterDriver.made = 0
    env = HostGoalEnv(lambda: CounterDriver(settable=False), episode_length=5, goal_pool_size=4)
    assert not env.settable
    actions = np.ones((3, 3, 2), np.float32) * np.array([1.0, 0.5, -1.0])[None, :, None]
    states = _rollout(env, actions)
    assert CounterDriver.made == 3  # the prototype serves the first slot
    assert sorted(np.asarray(states[-1].pipeline_state.instance).tolist()) == [0, 1, 2]
    np.testing.assert_allclose(np.asarray(states[-1].metrics["steps_seen"]), [3, 3, 3])
    by_instance = np.asarray(states[-1].sim_state)[np.argsort(np.asarray(states[-1].pipeline_state.instance))]
    assert len({tuple(np.round(row, 5)) for row in by_instance}) == 3  # three drivers, three positions
    limited = HostGoalEnv(lambda: CounterDriver(settable=False), episode_length=5, goal_pool_size=4, max_drivers=1)
    with pytest.raises(Exception, match="max_drivers=1"):
        jax.block_until_ready(jax.jit(jax.vmap(limited.reset))(jax.random.split(jax.random.PRNGKey(0), 2)))
    assert "max_drivers=1" in limited.failure and "reset" in limited.failure


def test_a_driver_that_breaks_its_declared_shapes_is_refused_naming_the_field():
    with pytest.raises(ValueError, match=r"goals\(4, 0\) gave states"):
        class WrongGoals(CounterDriver):
            def goals(self, num_goals, seed):
                return np.zeros((num_goals, 3), np.float32), np.zeros((num_goals, 4, 4, 3), np.uint8)
        HostGoalEnv(WrongGoals, episode_length=5, goal_pool_size=4)
    env = HostGoalEnv(lambda: CounterDriver(frame_shape=(4, 4, 3)), episode_length=5, goal_pool_size=4)
    env.prototype.observation_shape = (5, 5, 3)  # the driver now lies about its frames
    env.observation_shape = (5, 5, 3)
    # the driver's ValueError reaches the caller as jaxlib's runtime error; env.failure names it
    with pytest.raises(Exception):  # noqa: B017
        jax.block_until_ready(jax.jit(env.reset)(jax.random.PRNGKey(0)))
    assert "Observation.frame is (4, 4, 3) uint8, declared (5, 5, 3)" in env.failure


class FakeClock:
    def __init__(self):
        self.now, self.slept = 0.0, []

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.slept.append(seconds)
        self.now += seconds


class FlakyDriver(CounterDriver):
    def __init__(self, clock, work_s, drops=()):
        super().__init__(settable=False)
        self.clock, self.work_s, self.drops = clock, work_s, set(drops)
        self.sent = []

    def step(self, action):
        self.sent.append(self.clock.now)  # when the loop sent this action
        observation = super().step(action)
        self.clock.now += self.work_s.get(self.steps, 0.01)
        if self.steps in self.drops:
            raise FrameDropped(f"camera timeout {self.steps}")
        return observation


def test_the_loop_keeps_its_period_counts_late_steps_and_holds_a_dropped_frame():
    clock, said = FakeClock(), []
    driver = FlakyDriver(clock, work_s={3: 0.35}, drops=(5,))
    loop = FixedRateLoop(driver, period_s=0.1, clock=clock, sleep=clock.sleep, report=said.append)
    assert not is_settable(FixedRateLoop(CounterDriver(), period_s=0.1))  # real time is never replayed
    loop.begin_episode()
    frames = [loop.step(np.ones(2)) for _ in range(7)]
    periods = np.diff(driver.sent)
    # 10 Hz held by sleeping, except after step 3's 350 ms: step 4 starts late, and is counted.
    np.testing.assert_allclose(periods[[0, 1, 3, 4, 5]], 0.1, atol=1e-9)
    assert periods[2] == pytest.approx(0.35, abs=1e-9)
    metrics = loop.metrics(frames[-1].sim_state, np.zeros(2, np.float32))
    assert metrics["late_steps"] == 1 and metrics["dropped_frames"] == 1
    assert any(line.startswith("[control loop] step 4 started 250 ms late") for line in said)
    assert frames[4] is frames[3]  # step 5's frame was dropped: step 4's is held
    assert any("frame dropped" in line for line in said)
    loop.begin_episode()  # a new episode: fresh counts, and training's pause is not late
    clock.now += 30.0
    loop.step(np.ones(2))
    assert loop.metrics(frames[-1].sim_state, np.zeros(2, np.float32))["late_steps"] == 0


def test_the_loop_stops_after_too_many_dropped_frames_in_a_row():
    clock = FakeClock()
    loop = FixedRateLoop(FlakyDriver(clock, {}, drops=(2, 3, 4)), period_s=0.1, max_consecutive_drops=2,
                         clock=clock, sleep=clock.sleep, report=lambda line: None)
    loop.reset()
    loop.step(np.ones(2))
    loop.step(np.ones(2))
    loop.step(np.ones(2))
    with pytest.raises(TooManyDroppedFrames, match="3 frames in a row"):
        loop.step(np.ones(2))


def test_mujoco_c_door_moves_the_hand_as_mjx_does_and_its_state_round_trips():
    """Free space (the hand servo, substeps, integrator; the door untouched): MuJoCo's C engine
    and MJX agree to 1e-6 m over 50 random steps (float32 rounding: ~6e-8 measured)."""
    from envs_mjx.door import DoorConfig, DoorEnv
    from envs_mjx.host.mujoco_scene import MuJoCoDoor

    mjx_env = DoorEnv(DoorConfig(observation="sim_state", render_images=False))
    c_door = MuJoCoDoor(render=False)
    step = jax.jit(mjx_env.step)
    state, observation = jax.jit(mjx_env.reset)(jax.random.PRNGKey(0)), c_door.reset()
    rng = np.random.default_rng(1)
    errors = []
    for t in range(50):
        action = np.array([rng.uniform(-1, 1), rng.uniform(-1, -0.2), rng.uniform(-1, 1)], np.float32)  # away from the door
        if t == 20:
            saved = c_door.get_state()
        if t == 30:
            at_30 = observation.sim_state.copy()
        state, observation = step(state, jnp.asarray(action)), c_door.step(action)
        errors.append(np.abs(np.asarray(state.sim_state) - observation.sim_state))
    assert np.max(errors) < 1e-6
    assert float(observation.sim_state[3]) == 0.0  # the door stayed shut
    # set_state then the same actions: the same states, bit for bit.
    rng = np.random.default_rng(1)
    c_door.set_state(saved)
    for t in range(50):
        action = np.array([rng.uniform(-1, 1), rng.uniform(-1, -0.2), rng.uniform(-1, 1)], np.float32)
        if t < 20:
            continue
        if t == 30:
            np.testing.assert_array_equal(c_door.sim_state(), at_30)
        c_door.step(action)
    np.testing.assert_array_equal(c_door.sim_state(), observation.sim_state)


def test_the_scripted_door_controller_opens_the_door_on_mujoco_c():
    """Contacts work on the C engine: the hook pulls the handle bar (docs/scenes.md compares the
    two engines' contact episodes)."""
    from types import SimpleNamespace

    from envs_mjx.door import scripted_door_action
    from envs_mjx.host.mujoco_scene import MuJoCoDoor

    c_door = MuJoCoDoor(render=False)
    observation = c_door.reset()
    goal = np.array([-0.05, 0.49, 0.15, 0.6], np.float32)
    act = jax.jit(lambda s, g: scripted_door_action(SimpleNamespace(sim_state=s, goal=SimpleNamespace(sim_state=g))))
    for _ in range(100):
        observation = c_door.step(np.asarray(act(jnp.asarray(observation.sim_state), jnp.asarray(goal))))
    assert abs(float(observation.sim_state[3]) - 0.6) < 0.05


def _rows(folder):
    with open(os.path.join(folder, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


@pytest.mark.slow
def test_skewfit_trains_on_mujoco_c_door_from_pixels_and_resumes_bit_identically(tmp_path):
    from experiments import external

    out = str(tmp_path / "run")
    summary = external.main(["--env", "mujoco-door", "--preset", "quick", "--env-steps", "1000", "--out", out])
    for name in ("metrics.jsonl", "summary.json", "learning_curve.png", "goal_samples.png", "reached_goals.png"):
        assert os.path.exists(os.path.join(out, name)), name
    assert os.listdir(os.path.join(out, "videos", "final")) and os.listdir(os.path.join(out, "tensorboard"))
    notes = summary["notes"]["external_env"]
    assert {key: notes[key] for key in ("env", "settable", "control_period_s")} == \
        {"env": "mujoco-door", "settable": True, "control_period_s": None}
    assert [record["use"] for record in notes["goal_sets"]] == ["goal_pool", "eval_goal_set"]
    rows = _rows(out)
    assert {row["chunk"] for row in rows} == {0, 1, 2} and all("final_angle_difference" in row for row in rows)
    # experiments.evaluate repeats the last evaluation from the exports (the simulator's state
    # is in the snapshot) and runs fresh episodes.
    from experiments import evaluate

    result = evaluate.main([out])
    assert result["comparison"]["agrees_with_the_run"], result["comparison"]
    fresh = evaluate.main([out, "--episodes", "2"])
    assert np.asarray(fresh["per_episode"]["final_angle_difference"]["0"]).shape == (2, 2)
    # Resume from the checkpoint after chunk 1: the same rows, bit for bit.
    again = str(tmp_path / "again")
    shutil.copytree(out, again)
    shutil.rmtree(os.path.join(again, "checkpoints", "2"))
    external.main(["--resume", again])
    assert _rows(again) == rows


@pytest.mark.slow
def test_a_robot_at_10_hz_with_latency_a_dropped_frame_and_a_fault_stops_clearly_and_resumes(tmp_path, capsys):
    from experiments import external

    out, fault_file = str(tmp_path / "robot"), str(tmp_path / "fault_seen")
    flags = ["--env", "simulated-robot", "--preset", "quick", "--alpha", "-0.5", "--seeds", "1", "--num-envs", "1",
             "--episode-length", "20", "--env-steps", "1000", "--video-every", "0", "--control-hz", "10",
             "--robot-latency-ms", "30", "--robot-slow-steps", "45", "--robot-drop-frames", "60",
             "--robot-fault-at", "700", "--robot-fault-file", fault_file, "--out", out]
    with pytest.raises(SystemExit) as stopped:
        external.main(flags)
    message = str(stopped.value.code)
    assert "the env stopped the run: RobotFault in the driver's step: simulated driver fault at driver step 700" \
        in message
    assert "the newest checkpoint (after 1 chunks" in message and f"--resume {out}" in message
    printed = capsys.readouterr().out
    assert "[control loop] step 46 started" in printed and "ms late" in printed
    assert "[control loop] step 60: frame dropped" in printed
    rows = _rows(out)
    assert max(row["chunk"] for row in rows) == 1
    exploration = [row for row in rows if row["chunk"] == 1][0]
    assert exploration["train/exploration_final_step_period_s"] == pytest.approx(0.1, abs=0.02)
    external.main(["--resume", out])
    rows = _rows(out)
    assert max(row["chunk"] for row in rows) == 2 and os.path.exists(os.path.join(out, "summary.json"))


def test_fetch_push_through_gymnasium_is_settable_hides_its_goal_and_renders_placed_goals():
    from envs_mjx.host.gymnasium_env import GymnasiumGoalEnv

    env = GymnasiumGoalEnv("FetchPush-v4")
    assert env.observation_shape == (48, 48, 3) and env.action_size == 4 and env.sim_state_size == 3
    assert env.hidden_sites == ("target0",) and env.goal_set == "placed"  # Fetch's own goal marker is not drawn
    start = env.reset()
    saved = env.get_state()
    first = env.step(np.array([1.0, 0.0, 0.0, 0.0]))
    env.set_state(saved)
    again = env.step(np.array([1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(first.frame, again.frame)
    np.testing.assert_array_equal(first.sim_state, again.sim_state)
    assert not np.array_equal(first.frame, start.frame)  # the gripper moved in the picture
    states, frames = env.goals(3, seed=4)
    assert states.shape == (3, 3) and frames.shape == (3, 48, 48, 3)
    assert len({tuple(np.round(s, 4)) for s in states}) == 3  # three goals, the object at each
    assert _distinct(frames) == 3
    assert env.last_goals["goal_set"] == "placed" and env.last_goals["seed"] == 4
    np.testing.assert_array_equal(env.reset().frame, start.frame)  # every episode starts alike
    assert env.metrics(states[0], states[0]) == {"goal_distance": 0.0, "success": 1.0}
    far = env.metrics(states[0], states[0] + np.array([0.05, 0.12, 0.0], np.float32))  # 0.13 m away
    assert far["goal_distance"] == pytest.approx(0.13, abs=1e-6) and far["success"] == 0.0
    near = env.metrics(states[0], states[0] + np.array([0.0, 0.0, 0.03], np.float32))  # within Fetch's 0.05 m
    assert near["goal_distance"] == pytest.approx(0.03, abs=1e-6) and near["success"] == 1.0
    env.close()


def test_fetchs_own_goal_marker_moved_to_its_goal_changes_no_pixel_of_the_frame():
    """Fetch moves its goal marker (site target0, a red sphere) to the env's goal when it
    renders itself (`_render_callback`); the adapter renders through the renderer directly,
    with the marker transparent: moved onto the goal, in view, it changes no pixel. The same
    marker made opaque again draws red pixels there."""
    import mujoco

    from envs_mjx.host.gymnasium_env import GymnasiumGoalEnv

    env = GymnasiumGoalEnv("FetchPush-v4")
    start = env.reset().frame
    env.env.unwrapped._render_callback()  # the marker to the env's goal, as env.render() does
    np.testing.assert_array_equal(env._render(), start)
    model = env.parts.model
    model.site_rgba[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "target0"), 3] = 1.0
    shown = env._render()
    changed = np.any(shown != start, axis=-1)
    assert changed.sum() > 0  # the goal is in view: a drawn marker would show
    red = shown[changed].astype(int)
    assert np.all(red[:, 0] >= red[:, 1]) and np.any(red[:, 0] - red[:, 1] > 100), red
    env.close()


@pytest.mark.slow
def test_skewfit_and_rig_train_on_gymnasium_fetch_push_from_pixels(tmp_path):
    from experiments import external

    out = str(tmp_path / "fetch")
    summary = external.main(["--env", "gymnasium", "--gymnasium-id", "FetchPush-v4", "--preset", "quick",
                             "--seeds", "1", "--env-steps", "1000", "--video-every", "0", "--out", out])
    rows = _rows(out)
    assert sorted({row["alpha"] for row in rows}) == [-1.0, 0.0]
    assert all(np.isfinite(row["final_goal_distance"]) for row in rows)
    assert any("train/exploration_final_goal_distance" in row for row in rows)
    assert summary["notes"]["external_env"]["gymnasium_id"] == "FetchPush-v4"
    assert os.listdir(os.path.join(out, "videos", "final"))


def test_the_external_command_refuses_what_it_cannot_run_before_any_work(tmp_path, capsys):
    from experiments import external

    with pytest.raises(SystemExit):
        external.main(["--out", str(tmp_path / "a")])
    assert "--env is required: one of mujoco-door, simulated-robot, gymnasium" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        external.main(["--env", "simulated-robot", "--seeds", "2", "--alpha", "-0.5", "--out", str(tmp_path / "b")])
    assert "--robots 1: --alpha 1 value(s) x --seeds 2 x --num-envs 1 = 2 env slots" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        external.main(["--env", "mujoco-door", "--observation", "state", "--out", str(tmp_path / "c")])
    assert "an external env is seen through its frames only" in capsys.readouterr().err


def test_the_release_protocol_evaluates_the_external_door_on_its_exploration_envs_as_door():
    import argparse

    from experiments import external
    from experiments.runner import presets, protocol

    for env, expected in (("mujoco-door", True), ("gymnasium", False)):
        settings = external.task_settings(argparse.Namespace(env=env, episode_length=50))
        config = presets.image_task_configs(settings, "quick", None, protocol.RELEASE)[0]
        assert config.eval_on_exploration_envs is expected, env


def test_a_driver_of_your_own_loads_by_module_and_name_and_runs_at_its_control_period(tmp_path, capsys,
                                                                                     monkeypatch):
    from experiments import external

    with pytest.raises(SystemExit):
        external.main(["--env", "driver", "--out", str(tmp_path / "a")])
    assert "--env driver and --driver MODULE:FACTORY go together" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        external.main(["--env", "driver", "--driver", "no_colon", "--out", str(tmp_path / "b")])
    assert "need MODULE:FACTORY" in capsys.readouterr().err
    with pytest.raises(ValueError, match="cannot load 'missing' from module 'tests.test_host_envs'"):
        external.driver_factory("tests.test_host_envs:missing")
    (tmp_path / "my_robot.py").write_text(
        "from tests.test_host_envs import CounterDriver\n\n\n"
        "class Robot(CounterDriver):\n    control_period_s = 0.05\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    made = external.driver_factory("my_robot:Robot")()
    assert isinstance(made, FixedRateLoop) and made.period_s == 0.05  # hardware: at its own rate
    assert type(external.driver_factory("tests.test_host_envs:CounterDriver")()).__name__ == "CounterDriver"


# ----- Gymnasium envs without a placer, nested MuJoCo envs, refusals (issue 64) -------------------

def _distinct(frames):
    return len({frame.tobytes() for frame in frames})


def test_farthest_point_picks_spread_points_and_refuses_too_few_distinct_ones():
    from envs_mjx.host.gymnasium_env import farthest_point_indices

    rng = np.random.default_rng(0)
    corners = np.array([[0, 0], [0, 1], [1, 0], [1, 1]], np.float64)
    points = np.concatenate([rng.normal(0.5, 0.02, (200, 2)), corners + rng.normal(0, 0.01, (4, 2))])  # [204, 2]
    picked = farthest_point_indices(points, 5)
    assert set(picked[:4].tolist()) == {200, 201, 202, 203}  # the four corners before the crowded centre
    assert len(set(picked.tolist())) == 5
    np.testing.assert_array_equal(picked, farthest_point_indices(points, 5))  # deterministic
    with pytest.raises(ValueError, match="only 2 distinct points among 3; need 3"):
        farthest_point_indices(np.array([[0.0], [1.0], [1.0]]), 3)
    with pytest.raises(ValueError, match=r"count=0: need 1 <= count <= 3"):
        farthest_point_indices(np.zeros((3, 1)), 0)


def _goal_env_round_trip(env):
    """Steps change the frame; set_state then the same action repeats it bit for bit; goals()
    leaves the env as it was and repeats for the same seed. Returns goals(12, seed=5)."""
    start = env.reset()
    saved = env.get_state()
    action = np.ones(env.action_size) * 0.8
    moved = [env.step(action) for _ in range(5)][-1]
    assert not np.array_equal(moved.frame, start.frame)
    env.set_state(saved)
    again = [env.step(action) for _ in range(5)][-1]
    np.testing.assert_array_equal(moved.frame, again.frame)
    before = env.get_state()
    states, frames = env.goals(12, seed=5)
    np.testing.assert_array_equal(env.get_state(), before)
    assert states.shape == (12, env.sim_state_size) and frames.shape == (12, 48, 48, 3)
    repeat_states, repeat_frames = env.goals(12, seed=5)
    np.testing.assert_array_equal(states, repeat_states)
    np.testing.assert_array_equal(frames, repeat_frames)
    assert _distinct(frames) == 12  # every goal image differs
    record = env.last_goals
    assert record["goal_set"] == "reached" and record["seed"] == 5 and len(record["reset_seeds"]) == env.goal_episodes
    assert record["candidates"] == env.goal_episodes * (env.goal_steps + 1)
    return states, frames


def test_fetch_reach_has_no_object_to_place_so_its_goals_are_reached_states_spread_over_the_workspace():
    from envs_mjx.host.gymnasium_env import GymnasiumGoalEnv

    env = GymnasiumGoalEnv("FetchReach-v4", goal_episodes=6, goal_steps=30)  # 186 visited states (default 408)
    assert env.goal_set == "reached" and env.place_goal is None and env.render_path == "mujoco_renderer"
    assert env.hidden_sites == ("target0",)  # the env's own goal marker
    states, _ = _goal_env_round_trip(env)
    # The gripper's xyz: the goals span at least 20 cm on every axis (measured 0.45 / 0.64 /
    # 0.29 m); the start alone would span 0.
    assert np.all(states.max(axis=0) - states.min(axis=0) > 0.2), states
    with pytest.raises(ValueError, match="FetchReach-v4: goal_set='placed' needs a placer"):
        GymnasiumGoalEnv("FetchReach-v4", goal_set="placed")
    env.close()


def test_point_maze_is_found_inside_its_wrapper_env_and_its_goals_cover_the_maze():
    from envs_mjx.host.gymnasium_env import GymnasiumGoalEnv

    env = GymnasiumGoalEnv("PointMaze_UMaze-v3", goal_episodes=8, goal_steps=30)
    assert env.parts.where == "env; renderer env.point_env.mujoco_renderer"  # PointMazeEnv wraps a PointEnv
    assert env.hidden_sites == ("target",)  # the goal marker hidden, the ball (particle_site) drawn
    assert env.success_threshold == 0.45  # PointMaze's own
    states, _ = _goal_env_round_trip(env)
    maze = env.env.maze
    cells = {tuple(maze.cell_xy_to_rowcol(state)) for state in states}
    free = {(i, j) for i, row in enumerate(maze.maze_map) for j, cell in enumerate(row) if cell != 1}
    # U-maze: 7 free 1 m cells, centres from -1 to 1 m on both axes; the goals lie in them, in
    # both arms and at both ends (4 cells and 2.2 m / 2.3 m measured; one reset cell alone: 1 cell).
    assert cells <= free and len(cells) >= 4, (cells, free)
    assert np.all(states.max(axis=0) - states.min(axis=0) > 1.5), states
    env.close()


class FakeGoalEnv:
    """A gymnasium-like env for the refusals: a dot moved by the action (frames [H, W, 3])."""

    def __init__(self, render_mode=None, width=48, height=48, modes=("rgb_array",), dict_observations=True,
                 frozen=False, frame_shows_steps=False, samples_goals=True):
        import gymnasium

        self.metadata = {"render_modes": list(modes)}
        self.render_mode, self.size = render_mode, (height, width)
        self.dict_observations, self.frozen, self.frame_shows_steps = dict_observations, frozen, frame_shows_steps
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.position, self.steps = np.zeros(2), 0
        if not samples_goals:
            self._sample_goal = None

    def _observation(self):
        if not self.dict_observations:
            return self.position.copy()
        return {"observation": self.position.copy(), "achieved_goal": self.position.copy(),
                "desired_goal": np.zeros(2)}

    def reset(self, seed=None):
        self.position, self.steps = np.zeros(2), 0
        return self._observation(), {}

    def step(self, action):
        self.position = np.clip(self.position + 0.1 * np.asarray(action), -1, 1)
        self.steps += 1
        return self._observation(), 0.0, False, False, {}

    def _sample_goal(self):
        return self.np_random.uniform(-1, 1, 2)

    def _get_obs(self):
        return self._observation()

    def render(self):
        frame = np.zeros((*self.size, 3), np.uint8)
        if self.frame_shows_steps:  # a camera that sees a clock, not the dot
            frame[0, self.steps % self.size[1]] = 255
        elif not self.frozen:
            row, col = ((self.position + 1) / 2 * (np.array(self.size) - 1)).astype(int)
            frame[row, col] = 255
        return frame

    def close(self):
        pass


def test_envs_the_adapter_cannot_train_on_are_refused_at_construction_naming_what_is_missing():
    from envs_mjx.host.gymnasium_env import GymnasiumGoalEnv

    def make(**options):
        return lambda **kwargs: FakeGoalEnv(**kwargs, **options)

    fake = GymnasiumGoalEnv("Fake-v0", make_env=make())  # the fake itself is fine: not MuJoCo, not settable
    assert fake.render_path == "env.render()" and fake.get_state is None and fake.goal_set == "reached"
    assert _distinct(fake.goals(4, seed=0)[1]) == 4
    with pytest.raises(ValueError, match=r"^Reacher-v5: observations are ndarray, need a dict with 'observation', "
                                         r"'achieved_goal', 'desired_goal'"):
        GymnasiumGoalEnv("Reacher-v5")  # a real MuJoCo env without goals in its observations
    with pytest.raises(ValueError, match=r"^Fake-v0: no rgb_array rendering \(metadata render_modes \['human'\]\)"):
        GymnasiumGoalEnv("Fake-v0", make_env=make(modes=("human",)))
    with pytest.raises(ValueError, match=r"^Fake-v0: frames are \(32, 32, 3\) uint8, need \(48, 48, 3\)"):
        GymnasiumGoalEnv("Fake-v0", make_env=lambda **kwargs: FakeGoalEnv(**{**kwargs, "width": 32, "height": 32}))
    with pytest.raises(ValueError, match=r"^Fake-v0: the frames did not change over 10 random steps while its "
                                         r"observation did: the camera does not show what moves"):
        GymnasiumGoalEnv("Fake-v0", make_env=make(frozen=True))
    # A real one: FetchReach with a camera that looks up into the empty sky.
    sky = {"distance": 0.3, "elevation": 80.0, "azimuth": 180.0, "lookat": np.array([1.3, 0.75, 2.0])}
    with pytest.raises(ValueError, match="FetchReach-v4: the frames did not change over 10 random steps while"):
        GymnasiumGoalEnv("FetchReach-v4", camera=sky)
    with pytest.raises(ValueError, match=r"^Fake-v0: goal_set='placed' samples goals with the env's _sample_goal"):
        GymnasiumGoalEnv("Fake-v0", make_env=make(samples_goals=False), goal_set="placed",
                         place_goal=lambda env, goal: None)
    def place(env, goal):
        env.position = np.asarray(goal)

    clock = GymnasiumGoalEnv("Fake-v0", make_env=make(frame_shows_steps=True), place_goal=place)
    assert clock.goal_set == "placed"
    with pytest.raises(ValueError, match=r"^Fake-v0: the 4 placed goal images are all alike \(their achieved_goals "
                                         r"are not\): the camera does not show where the goals differ"):
        clock.goals(4, seed=0)
    with pytest.raises(ValueError, match=r"goal_set='all': one of reached, placed"):
        GymnasiumGoalEnv("Fake-v0", make_env=make(), goal_set="all")


@pytest.mark.slow
def test_metaworld_door_open_runs_on_this_mujoco_and_its_scripted_goals_open_the_door():
    """Meta-World 3.1.2 installed with --no-deps beside MuJoCo 3.17 (docs/external_envs.md);
    skipped where it is not installed (it is no dependency of the project)."""
    pytest.importorskip("metaworld")
    from envs_mjx.host.metaworld_env import metaworld_goal_env

    env = metaworld_goal_env("door-open-v3", goal_episodes=2, goal_steps=100)
    assert env.action_size == 4 and env.sim_state_size == 3 and env.render_path == "env.render()"
    assert "goal" in env.hidden_sites and env.goal_set == "reached"
    start = env.reset()
    saved = env.get_state()
    moved = [env.step(np.array([0.5, -0.5, 0.0, 1.0])) for _ in range(5)][-1]
    assert not np.array_equal(moved.frame, start.frame)
    env.set_state(saved)
    again = [env.step(np.array([0.5, -0.5, 0.0, 1.0])) for _ in range(5)][-1]
    np.testing.assert_array_equal(moved.frame, again.frame)
    states, frames = env.goals(8, seed=0)
    assert _distinct(frames) == 8
    # The handle's x: shut at 0.25 m, the task's target at -0.25 m; the scripted episodes open
    # the door most of the way (measured -0.28 m at step 100).
    assert states[:, 0].max() > 0.2 and states[:, 0].min() < -0.1, states
    assert "SawyerDoorOpenV3Policy" in env.last_goals["policy"]
    env.close()


def test_goal_set_options_belong_to_gymnasium_and_a_missing_metaworld_says_how_to_install_it(tmp_path, capsys,
                                                                                           monkeypatch):
    import sys

    from experiments import external

    with pytest.raises(SystemExit):
        external.main(["--env", "mujoco-door", "--goal-set", "reached", "--out", str(tmp_path / "a")])
    assert "--goal-set and --goal-policy are options of --env gymnasium" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        external.main(["--env", "gymnasium", "--goal-policy", "nocolon", "--out", str(tmp_path / "b")])
    assert "--goal-policy nocolon: need MODULE:FUNCTION, for --goal-set reached" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--goal-policy tests.test_host_envs:missing: cannot load 'missing'"):
        external.load_object("tests.test_host_envs:missing", "--goal-policy")
    monkeypatch.setitem(sys.modules, "metaworld", None)  # as where it is not installed
    with pytest.raises(SystemExit):
        external.main(["--env", "metaworld", "--out", str(tmp_path / "c")])
    assert "--env metaworld needs Meta-World: pip install --no-deps metaworld==3.1.2" in capsys.readouterr().err


def scripted_right(observation, rng):
    """A --goal-policy: always right, a little noise up and down."""
    return np.array([rng.uniform(-0.1, 0.1), 1.0])


def test_a_scripted_goal_policy_decides_the_reached_goals_and_is_recorded():
    from envs_mjx.host.gymnasium_env import GymnasiumGoalEnv

    env = GymnasiumGoalEnv("Fake-v0", make_env=lambda **kwargs: FakeGoalEnv(**kwargs), goal_policy=scripted_right,
                           goal_episodes=2, goal_steps=10)
    states, _ = env.goals(5, seed=0)
    assert np.all(states[:, 1] >= 0) and states[:, 1].max() == pytest.approx(1.0)  # only to the right
    assert env.last_goals["policy"] == "scripted_right" and env.last_goals["candidates"] == 22
    env.goal_policy = lambda observation, rng: np.zeros(3)
    with pytest.raises(ValueError, match=r"goal_policy returned an action of shape \(3,\), need \(2,\)"):
        env.goals(5, seed=0)
