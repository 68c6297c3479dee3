"""What a run's state is, and the static settings and results around it.

The carry (`LearnerCarry`: the runs' `RunState`s with leading [A, S] axes and the shared
`Clock`), what a chunk returns (`TrainOutputs`, `ChunkOutputs`), the static settings the
phases close over (`LearnerSpec`), and the small helpers over the run axes and the device
layout (`over_runs`, `run_mesh_of`, `keeping_layout`, `named`).

Vectorisation. Runs (alpha × seed) are `jax.vmap`-ed twice over the leading [A, S] axes;
alpha is an array in each run, so one program trains Skew-Fit and RIG side by side. The
schedule lives in a `Clock` that is NOT vmapped (all runs share it: same config, same
env-step count), so the schedule's `lax.cond`s keep a scalar predicate under vmap and
really skip the SAC warm-up, the VAE phase and the density pass instead of computing both
branches and selecting.

Shapes (per run): E envs, H steps, Z latent dim, A action dim, N = replay_capacity slots,
obs [*O] = [48, 48, 3] uint8 images or [2] float32 states.
    RunState.env_state       GoalEnvState with leading [E]
    RunState.eval_env_state  GoalEnvState with leading [num_eval_envs] (None when the
                             evaluation runs on the exploration envs)
    RunState.replay          ReplayBuffer (C = N / E rows × E envs, G episode slots per env)
    RunState.skew            SkewCache: cdf [N] float32 of p_skewed at the last refresh, ready []
    RunState.alpha           [] float32
    RunState.baseline        dict: the comparison method's state ({} for Skew-Fit, RIG and
                             RIG + HER; `LearnerSpec.method`, `skewfit_jax.method`)
Per-iteration metrics are scalars per run ([T, A, S] per chunk), with per-iteration phase
flags [T] saying which groups were measured (`skew_*` metrics are NaN for alpha = 0 runs,
which have no density pass).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
from flax import struct

from envs_mjx.base import Goal
from skewfit_jax import replay as replay_lib
from skewfit_jax import sharding
from skewfit_jax.goal_distribution import SkewCache
from skewfit_jax.learner_config import LearnerConfig
from skewfit_jax.method import Method
from skewfit_jax.observation_models import ObservationModel
from skewfit_jax.sac import SACConfig

Metrics = dict[str, jax.Array]


@struct.dataclass
class Clock:
    """Schedule state shared by every run (never vmapped). All [] arrays."""

    iteration: jax.Array  # int32, iterations completed
    env_steps: jax.Array  # int32, env steps per run so far (over its E envs)
    vae_phases: jax.Array  # int32, VAE phases run so far


@struct.dataclass
class RunState:
    """One (alpha, seed) run; shapes in the module docstring."""

    rng: jax.Array
    alpha: jax.Array
    env_state: Any
    eval_env_state: Any
    replay: replay_lib.ReplayBuffer
    skew: SkewCache
    model: Any
    sac: Any
    baseline: dict = struct.field(default_factory=dict)  # the comparison method's state (module docstring)


@struct.dataclass
class LearnerCarry:
    """THE carry: runs with leading [A, S] axes, and the shared clock."""

    runs: RunState
    clock: Clock


class TrainOutputs(NamedTuple):
    """What `train_chunk` returns besides the carry.

    iteration_metrics: dict name -> [T, A, S] float32, one value per iteration and run.
    phase_flags: dict group -> [T] bool ("sac", "vae", "skew"): whether the metrics named
      `<group>_*` were measured in that iteration (other groups are always measured).
    clock: the Clock after the chunk.
    snapshot: PolicySnapshot [A, S] of the runs at the end of the chunk (what its
      evaluation reads).
    buffer_metrics: dict `buffer_<name>` -> [A, S] of the task's `buffer_metrics` on each
      run's buffer at the end of the chunk ({} without them).
    """

    iteration_metrics: Metrics
    phase_flags: dict[str, jax.Array]
    clock: Clock
    snapshot: Any
    buffer_metrics: Metrics


class ChunkOutputs(NamedTuple):
    """What one chunk and its evaluation give (`learner.run_chunk`): the fields of
    `TrainOutputs`, and

    evaluated: bool, False during the pre-collection (no evaluation ran).
    evaluation_index: the evaluation's number (`learner.evaluation_index`), or None.
    evaluation: dict name -> [A, S] float32, the evaluation's means and the buffer metrics,
      or None when not evaluated.
    episodes: the evaluation's `Episodes` (device arrays: frames for videos), or None.
    seconds: {"training", "evaluation"}: the wall seconds of the chunk and of its evaluation.
    """

    iteration_metrics: Metrics
    phase_flags: dict[str, jax.Array]
    clock: Clock
    snapshot: Any
    buffer_metrics: Metrics
    evaluated: bool
    evaluation_index: int | None
    evaluation: Metrics | None
    episodes: Any
    seconds: dict[str, float]


PHASES = ("rollout", "sac", "vae", "refresh", "density", "evaluate")


class LearnerSpec(NamedTuple):
    """Everything static the phases close over (hashable config objects, arrays of the
    evaluation goal set, and `skewed_rows`: the alpha indices with alpha != 0)."""

    config: LearnerConfig
    env: Any
    model: ObservationModel
    sac_config: SACConfig
    replay_config: replay_lib.ReplayConfig
    eval_goals: Goal
    eval_goal_sampler: Callable[[jax.Array], Goal] | None
    skewed_rows: tuple[int, ...]
    buffer_metrics: Callable[[jax.Array, jax.Array], Metrics] | None
    devices: tuple | None = None  # more than one: the runs are sharded over them (`skewfit_jax.sharding`)

    @property
    def method(self) -> Method:
        """The method the config selects (`LearnerConfig.method`): the functions the phases call."""
        return self.config.method


def run_mesh_of(spec: LearnerSpec, carry: LearnerCarry):
    """The device mesh of the carry's runs, or None on one device."""
    if spec.devices is None or len(spec.devices) < 2:
        return None
    num_alphas, num_seeds = carry.runs.alpha.shape
    return sharding.run_mesh(num_alphas, num_seeds, spec.devices)


def over_runs(fn):
    """fn(run, clock) for every run of the [A, S] grid, the clock shared: ONE vmap over the
    A · S runs (leaves [A, S, ...] seen as [A · S, ...], results back to [A, S, ...]), so
    each jitted function inside (the env's step, the renderer, the networks) is batched once
    while tracing, not once per run axis: tracing is most of a cold start."""
    def apply(runs, clock):
        num_alphas, num_seeds = jax.tree.leaves(runs)[0].shape[:2]
        flat = jax.tree.map(lambda leaf: leaf.reshape((num_alphas * num_seeds,) + leaf.shape[2:]), runs)
        results = jax.vmap(fn, in_axes=(0, None))(flat, clock)
        return jax.tree.map(lambda leaf: leaf.reshape((num_alphas, num_seeds) + leaf.shape[1:]), results)

    return apply


def named(name: str, fn: Callable) -> Callable:
    """fn under `name`: the name jit gives its program (compile logs, profiles, HLO dumps)."""
    fn.__name__ = fn.__qualname__ = name
    return fn


def keeping_layout(spec: LearnerSpec, step: Callable, name: str) -> Callable:
    """step (carry -> (carry, outputs)) whose returned carry keeps the runs' device layout
    (`sharding.constrain_carry`; nothing on one device): applied once, at the jit boundary.
    `name`: the jitted program's name."""
    def constrained(carry):
        carry, outputs = step(carry)
        return sharding.constrain_carry(carry, run_mesh_of(spec, carry)), outputs

    return named(name, constrained)
