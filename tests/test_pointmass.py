"""Point-mass corridor geometry, the oracle reacher and the entropy grid."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from envs_mjx import pointmass

coords = st.floats(-2.0, 2.0, allow_nan=False, width=32)


def test_grid_has_2700_valid_cells_and_max_entropy_ln_2700():
    assert int(pointmass.valid_cell_mask().sum()) == 2700
    assert math.isclose(pointmass.max_grid_entropy(), math.log(2700))


@settings(max_examples=200, deadline=None)
@given(coords, coords)
def test_projection_is_valid_idempotent_and_nearest(x, y):
    point = jnp.array([x, y], jnp.float32)
    projected = pointmass.project_to_valid(point)
    assert bool(pointmass.is_valid(projected))
    np.testing.assert_array_equal(pointmass.project_to_valid(projected), projected)
    # Nearest: no valid point of a fine grid is closer (up to grid resolution).
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 201), np.linspace(-1, 1, 201)), -1).reshape(-1, 2)
    grid = grid[np.asarray(pointmass.is_valid(jnp.asarray(grid, jnp.float32)))]
    best = np.min(np.linalg.norm(grid - np.array([x, y]), axis=1))
    assert np.linalg.norm(np.asarray(projected) - np.array([x, y])) <= best + 1e-5


def test_valid_points_are_unchanged_and_block_points_go_to_nearest_edge():
    inside = jnp.array([[0.1, 0.4], [-0.45, 0.0], [0.0, -0.3], [0.3, 0.2]])
    expected = np.array([[0.1, 0.5], [-0.5, 0.0], [0.0, -0.5], [0.5, 0.2]])
    np.testing.assert_allclose(pointmass.project_to_valid(inside), expected, atol=1e-7)
    corridor = jnp.array([[-0.9, 0.1], [0.7, 0.7], [0.5, 0.5]])
    np.testing.assert_array_equal(pointmass.project_to_valid(corridor), corridor)


def test_oracle_reaches_noisy_goal_in_valid_set():
    goals = jnp.tile(jnp.array([[-1.0, -1.0]]), (20_000, 1))
    reached = pointmass.oracle_reach(jax.random.key(0), goals, 0.05)
    assert bool(jnp.all(pointmass.is_valid(reached)))
    # Half of the noise mass in each axis is clipped onto the walls at -1.
    assert abs(float(jnp.mean(reached[:, 0] == -1.0)) - 0.5) < 0.02
    assert abs(float(jnp.std(reached[:, 0][reached[:, 0] > -1.0])) - 0.05 * math.sqrt(1 - 2 / math.pi)) < 0.005


def test_uniform_samples_are_valid_and_cover_every_cell():
    points = pointmass.sample_uniform_valid(jax.random.key(1), 200_000)
    assert bool(jnp.all(pointmass.is_valid(points)))
    counts = np.asarray(pointmass.grid_histogram(points))
    mask = pointmass.valid_cell_mask()
    assert counts[~mask].sum() == 0
    assert counts[mask].min() > 0
    # 200k uniform samples: plug-in entropy within 0.01 nats of ln 2700.
    assert abs(float(pointmass.grid_entropy(points)) - math.log(2700)) < 0.01


def test_points_on_the_block_edges_are_binned_into_valid_cells():
    edges = jnp.array([[-0.5, 0.0], [0.0, -0.5], [-0.5, -0.5], [0.5, 0.0], [0.0, 0.5], [0.5, 0.5], [-0.5, 0.5]])
    ids = np.asarray(pointmass.grid_cell_ids(edges))
    assert pointmass.valid_cell_mask()[ids].all()


def test_entropy_of_a_single_point_is_zero_and_of_two_cells_is_ln2():
    assert float(pointmass.grid_entropy(jnp.full((10, 2), -0.99))) == 0.0
    two = jnp.array([[-0.99, -0.99]] * 5 + [[0.99, 0.99]] * 5)
    assert math.isclose(float(pointmass.grid_entropy(two)), math.log(2), rel_tol=1e-6)
