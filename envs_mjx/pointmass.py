"""The paper's 2-D point-mass corridor (appendix E.3 / E.5) and its oracle goal reacher.

Valid set: the closed square [-1, 1]^2 minus the OPEN inner square (-0.5, 0.5)^2,
a corridor of width 0.5 around a block. The agent starts at the bottom-left corner.
Pure JAX (no physics engine is needed for a point that lands where it is sent).

Shapes: points [..., 2] float32; grid cell ids [...] int32 in [0, cells^2).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

OUTER_HALF_WIDTH = 1.0
INNER_HALF_WIDTH = 0.5
START = (-1.0, -1.0)
ENTROPY_GRID_CELLS = 60


def is_valid(points: jax.Array) -> jax.Array:
    """[..., 2] -> [...] bool: inside the outer square and not in the open inner square."""
    inside_outer = jnp.all(jnp.abs(points) <= OUTER_HALF_WIDTH, axis=-1)
    inside_inner = jnp.all(jnp.abs(points) < INNER_HALF_WIDTH, axis=-1)
    return inside_outer & ~inside_inner


def project_to_valid(points: jax.Array) -> jax.Array:
    """Closest valid point (Euclidean) to each of points [..., 2].

    Clip to the outer square; a point left inside the open inner square goes to the
    nearest of the block's four edges (moving one coordinate to +-0.5).
    """
    clipped = jnp.clip(points, -OUTER_HALF_WIDTH, OUTER_HALF_WIDTH)
    x, y = clipped[..., 0], clipped[..., 1]
    # Distance to the block's right, left, top and bottom edges.
    gaps = jnp.stack([INNER_HALF_WIDTH - x, x + INNER_HALF_WIDTH, INNER_HALF_WIDTH - y, y + INNER_HALF_WIDTH], -1)
    nearest_edge = jnp.argmin(gaps, axis=-1)
    pushed_x = jnp.where(nearest_edge == 0, INNER_HALF_WIDTH, jnp.where(nearest_edge == 1, -INNER_HALF_WIDTH, x))
    pushed_y = jnp.where(nearest_edge == 2, INNER_HALF_WIDTH, jnp.where(nearest_edge == 3, -INNER_HALF_WIDTH, y))
    inside_inner = jnp.all(jnp.abs(clipped) < INNER_HALF_WIDTH, axis=-1)
    return jnp.where(inside_inner[..., None], jnp.stack([pushed_x, pushed_y], -1), clipped)


def oracle_reach(rng: jax.Array, goals: jax.Array, noise_std: float = 0.05) -> jax.Array:
    """The paper's near-perfect goal reacher: goal + N(0, noise_std^2), moved to the closest valid point.

    [N, 2] goals -> [N, 2] reached valid states.
    """
    noisy = goals + noise_std * jax.random.normal(rng, goals.shape, goals.dtype)
    return project_to_valid(noisy)


def sample_uniform_valid(rng: jax.Array, num: int) -> jax.Array:
    """`num` points uniform over the valid set. [num, 2]

    Exact: pick one of the 8 rectangles tiling the corridor with probability
    proportional to its area, then a uniform point inside it.
    """
    tile_lo = jnp.array([[-1.0, -1.0], [-0.5, -1.0], [0.5, -1.0], [-1.0, -0.5], [0.5, -0.5], [-1.0, 0.5], [-0.5, 0.5], [0.5, 0.5]])
    tile_size = jnp.array([[0.5, 0.5], [1.0, 0.5], [0.5, 0.5], [0.5, 1.0], [0.5, 1.0], [0.5, 0.5], [1.0, 0.5], [0.5, 0.5]])
    areas = tile_size[:, 0] * tile_size[:, 1]
    k_tile, k_pos = jax.random.split(rng)
    tiles = jax.random.choice(k_tile, 8, (num,), p=areas / jnp.sum(areas))
    offsets = jax.random.uniform(k_pos, (num, 2))
    return tile_lo[tiles] + offsets * tile_size[tiles]


def grid_cell_ids(points: jax.Array, cells: int = ENTROPY_GRID_CELLS) -> jax.Array:
    """Cell of each valid point on a cells x cells grid over [-1, 1]^2. [..., 2] -> [...] int32 (row-major x, y).

    Points on the block's left/bottom edge (coordinate exactly -0.5) sit on the border
    between a valid and a block cell; they are binned into the valid neighbour.
    """
    scale = cells / (2.0 * OUTER_HALF_WIDTH)
    index = jnp.clip(jnp.floor((points + OUTER_HALF_WIDTH) * scale).astype(jnp.int32), 0, cells - 1)
    block_lo, block_hi = _block_cell_range(cells)
    in_block = jnp.all((index >= block_lo) & (index < block_hi), axis=-1)
    # Inside the block a valid point can only be on its low edges: step that coordinate down.
    on_low_edge = points <= -INNER_HALF_WIDTH
    stepped = jnp.where(on_low_edge, index - 1, index)
    index = jnp.where(in_block[..., None], stepped, index)
    return index[..., 0] * cells + index[..., 1]


def _block_cell_range(cells: int) -> tuple[int, int]:
    lo = (OUTER_HALF_WIDTH - INNER_HALF_WIDTH) * cells / (2.0 * OUTER_HALF_WIDTH)
    hi = (OUTER_HALF_WIDTH + INNER_HALF_WIDTH) * cells / (2.0 * OUTER_HALF_WIDTH)
    if not (float(lo).is_integer() and float(hi).is_integer()):
        raise ValueError(f"cells={cells}: the block edges must fall on cell borders (cells divisible by 4)")
    return int(lo), int(hi)


def valid_cell_mask(cells: int = ENTROPY_GRID_CELLS) -> np.ndarray:
    """[cells * cells] bool: cells of the grid that lie in the valid set."""
    lo, hi = _block_cell_range(cells)
    index = np.arange(cells)
    in_block_1d = (index >= lo) & (index < hi)
    return ~(in_block_1d[:, None] & in_block_1d[None, :]).reshape(-1)


def valid_cell_centres(cells: int) -> tuple[np.ndarray, np.ndarray]:
    """The centres of the valid cells of a cells x cells grid over [-1, 1]^2 (cells divisible
    by 4) and their ids (`grid_cell_ids`, row-major x, y): ([n, 2] float32, [n] int32)."""
    if not isinstance(cells, (int, np.integer)) or isinstance(cells, bool) or cells < 4 or cells % 4:
        raise ValueError(f"cells={cells!r} must be an int >= 4 divisible by 4 (the block edges fall on cell borders)")
    ids = np.flatnonzero(valid_cell_mask(cells)).astype(np.int32)
    width = 2.0 * OUTER_HALF_WIDTH / cells
    centres = np.stack([ids // cells, ids % cells], axis=-1) * width - OUTER_HALF_WIDTH + width / 2
    return centres.astype(np.float32), ids


def max_grid_entropy(cells: int = ENTROPY_GRID_CELLS) -> float:
    """ln(number of valid cells): the entropy of the uniform distribution on the grid (ln 2700 for 60)."""
    return math.log(int(valid_cell_mask(cells).sum()))


def grid_histogram(points: jax.Array, cells: int = ENTROPY_GRID_CELLS, weights: jax.Array | None = None) -> jax.Array:
    """[N, 2] points (optionally weighted [N]) -> [cells * cells] float32 counts."""
    ids = grid_cell_ids(points, cells)
    weights = jnp.ones(ids.shape, jnp.float32) if weights is None else weights
    return jnp.zeros(cells * cells, jnp.float32).at[ids].add(weights)


def grid_entropy(points: jax.Array, cells: int = ENTROPY_GRID_CELLS, weights: jax.Array | None = None) -> jax.Array:
    """Entropy (nats) of the empirical distribution of points [N, 2] on the grid. []"""
    counts = grid_histogram(points, cells, weights)
    probs = counts / jnp.sum(counts)
    return -jnp.sum(jnp.where(probs > 0, probs * jnp.log(jnp.where(probs > 0, probs, 1.0)), 0.0))
