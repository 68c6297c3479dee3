"""The point-mass corridor as an RL environment (envs_mjx/pointmass_env.py, paper E.5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import pointmass
from envs_mjx.base import start_next_episode
from envs_mjx.pointmass_env import PointMassConfig, PointMassEnv


def test_speed_is_at_most_one_and_the_block_is_a_wall():
    env = PointMassEnv()
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 256))
    np.testing.assert_array_equal(np.asarray(state.obs), np.full((256, 2), -1.0, np.float32))
    step = jax.jit(jax.vmap(env.step))
    for k in range(60):
        actions = 3.0 * jax.random.normal(jax.random.PRNGKey(k + 1), (256, 2))  # far outside [-1, 1]
        new_state = step(state, actions)
        moved = np.linalg.norm(np.asarray(new_state.obs - state.obs), axis=-1)
        assert moved.max() <= env.config.dt * env.config.max_speed + 1e-6
        assert bool(jnp.all(pointmass.is_valid(new_state.obs)))
        state = new_state
    assert np.all(np.asarray(state.step_count) == 60)
    # Random walks for 60 steps do leave the start corner.
    assert np.linalg.norm(np.asarray(state.obs) + 1.0, axis=-1).max() > 1.0


def test_reward_metrics_and_episodes():
    env = PointMassEnv(PointMassConfig(episode_length=3))
    goal = env.goal_at(jnp.array([-1.0, 0.0]))
    state = env.reset_with_goal(jax.random.PRNGKey(0), goal)
    state = env.step(state, jnp.array([0.0, 1.0]))  # up by dt * 1 = 0.2
    np.testing.assert_allclose(np.asarray(state.obs), [-1.0, -0.8], atol=1e-6)
    assert float(state.metrics["distance"]) == pytest.approx(0.8, abs=1e-6)
    assert float(state.reward) == pytest.approx(-0.8, abs=1e-6)
    state = env.step(env.step(state, jnp.zeros(2)), jnp.zeros(2))
    assert float(state.done) == 1.0
    next_state = start_next_episode(env, state)
    np.testing.assert_array_equal(np.asarray(next_state.obs), [-1.0, -1.0])
    assert int(next_state.episode_id) == 1 and int(next_state.step_count) == 0
    goals = env.eval_goal_set(jax.random.PRNGKey(1), 500)
    assert goals.image.shape == (500, 2) and bool(jnp.all(pointmass.is_valid(goals.sim_state)))


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match=r"dt \* max_speed = 0.6 must be < 0.5"):
        PointMassConfig(dt=0.6)
    with pytest.raises(ValueError, match=r"episode_length=0"):
        PointMassConfig(episode_length=0)


def test_walls_stop_one_coordinate_and_let_the_other_slide():
    from envs_mjx.pointmass_env import move_with_walls

    # Left of the block, pushing right and up: x stops on the face, y moves.
    np.testing.assert_allclose(np.asarray(move_with_walls(jnp.array([-0.6, 0.0]), jnp.array([0.15, 0.1]))),
                               [-0.5, 0.1], atol=1e-6)
    # Below the block, pushing up: y stops on the bottom face.
    np.testing.assert_allclose(np.asarray(move_with_walls(jnp.array([0.2, -0.55]), jnp.array([0.0, 0.2]))),
                               [0.2, -0.5], atol=1e-6)
    # Outer wall.
    np.testing.assert_allclose(np.asarray(move_with_walls(jnp.array([0.95, 0.9]), jnp.array([0.1, 0.2]))),
                               [1.0, 1.0], atol=1e-6)


def test_the_goal_grid_is_the_centre_of_every_valid_cell():
    env = PointMassEnv()
    goals, ids = env.goal_grid(20)
    assert goals.sim_state.shape == (300, 2) and ids.shape == (300,)  # 400 cells, 100 in the block
    assert bool(jnp.all(pointmass.is_valid(goals.sim_state)))
    np.testing.assert_array_equal(np.asarray(pointmass.grid_cell_ids(goals.sim_state, 20)), ids)
    np.testing.assert_allclose(np.asarray(goals.sim_state[0]), [-0.95, -0.95])  # cell (0, 0)
    for bad in (6, 0, 2.0):
        with pytest.raises(ValueError, match="divisible by 4"):
            env.goal_grid(bad)
