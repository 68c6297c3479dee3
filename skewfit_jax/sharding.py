"""Runs spread over the devices of one host: the carry's [A, S] run axes sharded with jax.sharding.

    mesh = run_mesh(num_alphas, num_seeds, jax.devices()[:N])   # a (a, s) grid, a * s = N
    carry = place_carry(carry, mesh)                             # runs split, the clock replicated
    carry = constrain_carry(carry, mesh)                         # inside jit: keep that layout

Every run's work is its own (the runs are vmapped), so XLA's SPMD partitioner gives each
device the runs of its block of the grid and the same jitted program trains R runs on N
devices; only the skew refresh, which picks the alpha != 0 rows, moves data between them.
The grid: a devices along the alpha axis and s along the seed axis, a dividing A and s
dividing S (`grid_shape`). One device is the plain single-device program.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXES = ("alpha", "seed")


def grid_shape(num_alphas: int, num_seeds: int, num_devices: int) -> tuple[int, int]:
    """(a, s) with a * s = num_devices, a | num_alphas, s | num_seeds; the most devices on the
    alpha axis. Raises ValueError naming the device counts that would fit."""
    if not isinstance(num_devices, (int, np.integer)) or num_devices < 1:
        raise ValueError(f"devices={num_devices!r} must be an int >= 1")
    for a in range(min(num_devices, num_alphas), 0, -1):
        if num_devices % a == 0 and num_alphas % a == 0 and num_seeds % (num_devices // a) == 0:
            return a, num_devices // a
    fitting = sorted({a * s for a in range(1, num_alphas + 1) if num_alphas % a == 0
                      for s in range(1, num_seeds + 1) if num_seeds % s == 0})
    raise ValueError(f"devices={num_devices}: {num_alphas} alphas x {num_seeds} seeds do not split over "
                     f"{num_devices} devices as a grid (a devices over the alphas, s over the seeds, a dividing "
                     f"{num_alphas} and s dividing {num_seeds}); device counts that fit: {fitting}")


def run_mesh(num_alphas: int, num_seeds: int, devices) -> Mesh:
    devices = list(devices)
    a, s = grid_shape(num_alphas, num_seeds, len(devices))
    return Mesh(np.array(devices, dtype=object).reshape(a, s), AXES)


def _leaf_sharding(mesh: Mesh, leaf, run_axes: bool) -> NamedSharding:
    """Split over the [A, S] run axes, or replicated: the clock, and zero-size leaves (MJX's
    empty fields, e.g. `act` [A, S, E, 0] of a scene without actuator state), which a program
    returns replicated whatever it was asked, so a split one would not fit the next call."""
    if run_axes and getattr(leaf, "ndim", 0) >= 2 and getattr(leaf, "size", 1) > 0:
        return NamedSharding(mesh, PartitionSpec(*AXES))
    return NamedSharding(mesh, PartitionSpec())


def carry_shardings(carry, mesh: Mesh):
    """A pytree like carry (a `learner.LearnerCarry`) of NamedShardings: every leaf of
    carry.runs split over its leading [A, S] axes (zero-size ones replicated), the clock
    replicated."""
    runs = jax.tree.map(lambda leaf: _leaf_sharding(mesh, leaf, True), carry.runs)
    clock = jax.tree.map(lambda leaf: _leaf_sharding(mesh, leaf, False), carry.clock)
    return carry.replace(runs=runs, clock=clock)


def place_carry(carry, mesh: Mesh):
    """carry on the mesh (`carry_shardings`)."""
    return jax.device_put(carry, carry_shardings(carry, mesh))


def constrain_carry(carry, mesh: Mesh | None):
    """Inside jit: the carry keeps the layout of `carry_shardings` (None: unchanged)."""
    if mesh is None:
        return carry
    return jax.lax.with_sharding_constraint(carry, carry_shardings(carry, mesh))

