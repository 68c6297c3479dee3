"""`--observation state`: the image tasks' learner on the simulator state instead of frames.

The env's "sim_state" observation mode holds the state where images were (observation,
state.image, goal.image) with the physics unchanged; the task then takes the identity
encoder with an MLP VAE, and options that only concern images are refused.
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import door as door_env
from experiments import door
from experiments.runner import cli, presets


def _rollout(env, actions):
    """Final state and per-step sim_states [T, S] of one episode from the start state."""
    state = env.reset_with_goal(jax.random.PRNGKey(1), env.sample_goal(jax.random.PRNGKey(2)))

    def step(state, action):
        state = env.step(state, action)
        return state, state.sim_state

    return jax.lax.scan(step, state, actions)


def test_door_sim_state_observations_hold_the_state_and_leave_the_physics_alone():
    actions = jax.random.uniform(jax.random.PRNGKey(0), (6, 3), minval=-1.0, maxval=1.0)
    images_off = door_env.DoorEnv(door_env.DoorConfig(render_images=False))
    states = door_env.DoorEnv(door_env.DoorConfig(observation="sim_state", render_images=False))
    _, trajectory_images = jax.jit(lambda a: _rollout(images_off, a))(actions)
    final, trajectory_states = jax.jit(lambda a: _rollout(states, a))(actions)
    # The same physics: two programs (the observation differs), so to float32 rounding.
    np.testing.assert_allclose(trajectory_states, trajectory_images, rtol=1e-6, atol=1e-7)
    assert np.abs(np.diff(np.asarray(trajectory_states), axis=0)).max() > 1e-3  # the hand moved
    assert final.obs.dtype == jnp.float32 and final.obs.shape == (4,)
    np.testing.assert_array_equal(final.obs, final.sim_state)
    np.testing.assert_array_equal(final.image, final.sim_state)
    np.testing.assert_array_equal(final.goal.image, final.goal.sim_state)
    np.testing.assert_array_equal(states.initial_sim_state(), np.append(door_env.HAND_START, 0.0))


def test_door_reach_goals_keep_the_door_closed_and_draw_the_hand_as_the_evaluation_goals():
    env = door_env.DoorEnv(door_env.DoorConfig(observation="sim_state", render_images=False))
    keys = jax.random.split(jax.random.PRNGKey(3), 16)
    goals = jax.jit(jax.vmap(env.sample_reach_goal))(keys)
    states = np.asarray(goals.sim_state)
    np.testing.assert_array_equal(states[:, 3], 0.0)  # the door as a fresh env starts: closed
    assert (states[:, :3] >= door_env.HAND_LOW - 1e-6).all() and (states[:, :3] <= door_env.HAND_HIGH + 1e-6).all()
    in_front = jax.vmap(lambda s: door_env.door_frame_coordinates(s[:2], s[3])[1])(goals.sim_state)
    assert (np.asarray(in_front) >= door_env.GOAL_CLEARANCE - 1e-4).all()
    assert np.unique(states[:, :3], axis=0).shape[0] == 16  # every key its own hand position
    # The hand of a reach goal is the one sample_goal_configuration draws for angle 0.
    qpos, _, _ = jax.jit(jax.vmap(lambda k: env.sample_goal_configuration(k, jnp.zeros(()))))(keys)
    np.testing.assert_allclose(states[:, :3], np.asarray(qpos)[:, :3], atol=1e-6)


def parse(*flags: str):
    return cli.parse_args(presets.parser("door", ""), ["--out", "unused", *flags])


def test_the_door_task_on_states_takes_the_identity_encoder_and_state_goals(tmp_path):
    task = presets.build_image_task("door", parse("--preset", "quick", "--observation", "state"))
    assert task.env.config.observation == "sim_state" and not task.env.config.render_images
    assert task.model.name == "identity_mlp_vae" and task.model.observation_shape == (4,)
    np.testing.assert_array_equal(task.eval_goals.image, task.eval_goals.sim_state)  # goals are states
    assert task.notes["observation"] == "state" and "vae_config" not in task.notes
    assert task.num_goal_samples == presets.STATE_GOAL_SAMPLES
    model_config = task.notes["state_model_config"]
    assert model_config["initial_output"] == list(np.append(door_env.HAND_START, 0.0).astype(np.float32).tolist())
    assert model_config["num_latent_samples"] == task.notes["density"]["num_latent_samples"] == 2
    # The initial p_phi sits on the start state (what the first exploration goals come from).
    state = task.model.init(jax.random.PRNGKey(0))
    np.testing.assert_allclose(state.shift, task.env.initial_sim_state())
    path = tmp_path / "goal_samples.png"
    task.plot_goal_samples(str(path), np.zeros((2, 1, 20, 4), np.float32), [-0.5, 0.0])
    assert path.stat().st_size > 1000
    assert not presets.observes_states(parse("--preset", "quick"))  # images unless asked (the slow tier builds it)


@pytest.mark.parametrize("flags, message", [
    (["--door-arm"], "--door-arm=True"),
    (["--beta", "5"], "--beta=5.0"),
    (["--density-dtype", "bfloat16"], "--density-dtype=bfloat16"),
])
def test_image_only_options_are_refused_with_state_observations(flags, message, tmp_path, capsys):
    with pytest.raises(SystemExit):
        door.main(["--observation", "state", "--out", str(tmp_path / "run"), *flags])
    err = capsys.readouterr().err
    assert message in err and "applies to image observations only" in err
    assert not (tmp_path / "run").exists()


def test_registered_image_tasks_have_no_state_observations():
    with pytest.raises(ValueError, match="--observation state: task 'toy' is registered"):
        presets.ENV_FACTORIES["toy"] = lambda episode_length: None
        try:
            presets._make_env("toy", 10, parse("--observation", "state"))
        finally:
            del presets.ENV_FACTORIES["toy"]


@pytest.mark.slow
def test_door_on_states_runs_and_records_its_observation(tmp_path):
    out = str(tmp_path / "run")
    door.main(["--preset", "quick", "--observation", "state", "--seeds", "1", "--alpha", "-0.5", "0",
               "--env-steps", "1000", "--out", out])
    with open(os.path.join(out, "summary.json")) as f:
        summary = json.load(f)
    assert summary["notes"]["observation"] == "state"
    rows = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    final = [row for row in rows if row["chunk"] == 2 and row.get("evaluated")]
    assert len(final) == 2 and all(np.isfinite(row["final_hand_distance"]) for row in final)
    skewed = [row["train/skew_valid_slots"] for row in rows if row.get("train/skew_valid_slots") is not None]
    assert skewed and max(skewed) > 0  # the density pass ran on the states
    assert os.path.isfile(os.path.join(out, "goal_samples.png")) and not os.path.exists(os.path.join(out, "videos"))
    from experiments import evaluate

    reach = evaluate.main([out, "--episodes", "3", "--goals", "reach"])
    assert reach["goals"] == "reach" and len(reach["per_episode"]["final_hand_distance"]["-0.5"][0]) == 3
    with pytest.raises(SystemExit, match="--video: the observations of door are states"):
        evaluate.main([out, "--episodes", "2", "--video", "--out", str(tmp_path / "video")])
    assert not (tmp_path / "video").exists()  # refused before any work
