"""On-device ring replay buffer of uint8 frames for E parallel environments (docs/settings.md,
'Skew weights', 'Relabelling').

Layout: time-major rows, one column per environment.
    C = capacity_per_env = capacity // num_envs rows; row r, column e is one slot.
    Every `add_step` writes one row (the E frames of one environment step) at
    `write_row = steps_written % C`, overwriting the oldest row once the ring is full.
    Flat slot index n = row · E + env (the arrays reshape to [C·E, ...] for free), so
    skew weights / log-densities over the buffer are [N = C·E] vectors in that order.

Per-slot storage (images stored once; there is no next_obs copy):
    frames                 [C, E, 48, 48, 3] uint8   (or [C, E, D] float32 state observations
                                               with ReplayConfig(image_shape=(D,),
                                               observation_dtype="float32"))
    actions                [C, E, A] float32   action taken at this frame (unused on the
                                               last frame of an episode)
    latents                [C, E, Z] float32   encoder mean of the frame (refreshed)
    latent_log_vars        [C, E, Z] float32   the encoder's log-variance of the frame at the
                                               last refresh (models with a posterior,
                                               `refresh_latents(..., with_log_vars=True)`;
                                               zeros otherwise): the density pass reads it
                                               with `latents` instead of encoding again
    episode_ids            [C, E] int32        per-env episode counter (0, 1, 2, ...)
    time_in_episode        [C, E] int32        0 on the first frame of an episode
    has_successor          [C, E] bool         the next row of the same column holds the
                                               next frame of the same episode
    scored                 [C, E] bool         written before the last `refresh_latents`:
                                               valid for skew weights (docs/settings.md, 'Skew weights');
                                               slots written since then get weight 0
Per-episode storage (a goal is per episode; G = capacity_per_env // min_episode_frames + 2
episode slots per env, episode k of env e in slot k % G, which covers every episode that
still has a frame in the ring):
    goal_latents           [G, E, Z] float32   the goal the policy pursued in that episode
                                               (refreshed)
    goal_observations      [G, E, *O]          the goal's observation: the buffer frame for
                                               buffer goals, the decoded image for prior goals
                                               (the learner decides), what the refresh encodes
Per-env state: current_episode_ids [E], current_time_in_episode [E]; scalar steps_written.
The env index of a slot is its column (flat index n % E); it is not stored.

Index arithmetic. Because each column is written in time order, the transition stored at
(r, e) has its next frame at ((r + 1) % C, e), and the frames of the same episode after it
are rows (r + k) % C, k = 1 … L, where L is found by binary search (episode ids are
non-decreasing along a column in write order) bounded by the newest written row, so a
future goal never crosses an episode boundary and never lands on an unwritten or
overwritten slot.

Episodes. An episode of H actions is H + 1 frames: the caller writes its final frame too
(its action is ignored and it has no successor), then the next episode's first frame with
`episode_starts` True. The first frame written for an environment always starts an episode.

Relabelled RL batches (`sample_rl_batch`), B transitions drawn uniformly over slots with a
successor. Static counts n_sampled = floor(B · f_sampled), n_future = floor(B · f_future),
n_rollout = B − n_sampled − n_future; rows [0, n_rollout) keep the rollout goal, rows
[n_rollout, n_rollout + n_sampled) take the caller's sampled goals (from the skewed buffer
or the VAE prior), the rest a future achieved state of the same episode, uniform over
t+1 … end (inclusive). reward = −‖z_goal − z_next‖₂ on the buffer's current latents.
`refresh_latents` re-encodes the frames AND the episodes' goal observations, so right after a
refresh every latent a batch can contain (observation, next observation, rollout goal,
future goal) is the current encoder's mean of its observation (docs/settings.md, 'SAC').
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from skewfit_jax.skew import sample_indices

IMAGE_SHAPE: tuple[int, int, int] = (48, 48, 3)
RELEASE_RELABEL_FRACTIONS: tuple[float, float, float] = (0.2, 0.5, 0.3)  # rollout, sampled, future
OBSERVATION_DTYPES: tuple[str, ...] = ("uint8", "float32")


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """capacity: total transitions (paper: 100,000), a multiple of num_envs with at least
    2 rows per env. num_envs: E. action_dim: A. latent_dim: Z."""

    capacity: int = 100_000
    num_envs: int = 1
    action_dim: int = 3
    latent_dim: int = 16
    image_shape: tuple[int, ...] = IMAGE_SHAPE
    # Addition for low-dimensional observations (the point-mass states, [2] float32):
    # the per-slot observation is `image_shape` of this dtype; images stay uint8.
    observation_dtype: str = "uint8"
    # Every episode has at least this many frames (the learner's: H + 1); sizes the
    # per-episode goal storage (G = capacity_per_env // min_episode_frames + 2 per env).
    min_episode_frames: int = 1

    def __post_init__(self):
        for name in ("capacity", "num_envs", "action_dim", "latent_dim", "min_episode_frames"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ReplayConfig.{name}={value!r} must be an int >= 1")
        if self.capacity % self.num_envs != 0:
            raise ValueError(
                f"ReplayConfig.capacity={self.capacity} must be a multiple of num_envs={self.num_envs}"
            )
        if self.capacity // self.num_envs < 2:
            raise ValueError(
                f"ReplayConfig.capacity={self.capacity} must hold at least 2 rows per env "
                f"(num_envs={self.num_envs}), i.e. capacity >= {2 * self.num_envs}"
            )
        if (not isinstance(self.image_shape, tuple) or len(self.image_shape) < 1
                or any(not isinstance(d, int) or d < 1 for d in self.image_shape)):
            raise ValueError(f"ReplayConfig.image_shape={self.image_shape!r} must be a non-empty tuple of ints >= 1 "
                             "((H, W, C) for images, (D,) for state observations)")
        if self.observation_dtype not in OBSERVATION_DTYPES:
            raise ValueError(f"ReplayConfig.observation_dtype={self.observation_dtype!r} is not one of {OBSERVATION_DTYPES}")

    @property
    def capacity_per_env(self) -> int:
        return self.capacity // self.num_envs

    @property
    def episode_slots_per_env(self) -> int:
        """G: per-env episode slots; any G consecutive episode ids map to distinct slots."""
        return self.capacity_per_env // self.min_episode_frames + 2


def validate_relabel_fractions(fractions) -> tuple[float, float, float]:
    """(rollout, sampled, future): three floats in [0, 1] summing to 1 (within 1e-6)."""
    if len(fractions) != 3:
        raise ValueError(f"fractions={fractions!r} must be (rollout, sampled, future)")
    values = tuple(float(f) for f in fractions)
    if any(not math.isfinite(f) or f < 0 or f > 1 for f in values) or abs(sum(values) - 1.0) > 1e-6:
        raise ValueError(f"fractions={fractions!r} must be three numbers in [0, 1] summing to 1")
    return values


def relabel_counts(batch_size: int, fractions=RELEASE_RELABEL_FRACTIONS) -> tuple[int, int, int]:
    """Static (n_rollout, n_sampled, n_future) for a batch of batch_size transitions."""
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r} must be a Python int >= 1")
    _, sampled, future = validate_relabel_fractions(fractions)
    n_sampled = int(math.floor(batch_size * sampled + 1e-9))
    n_future = int(math.floor(batch_size * future + 1e-9))
    return batch_size - n_sampled - n_future, n_sampled, n_future


# ----------------------------------------------------------------------------- buffer


@struct.dataclass
class ReplayBuffer:
    """See the module docstring for shapes. C rows × E envs."""

    frames: jax.Array
    actions: jax.Array
    latents: jax.Array
    latent_log_vars: jax.Array
    goal_latents: jax.Array
    goal_observations: jax.Array
    episode_ids: jax.Array
    time_in_episode: jax.Array
    has_successor: jax.Array
    scored: jax.Array
    current_episode_ids: jax.Array
    current_time_in_episode: jax.Array
    steps_written: jax.Array  # [] int32, number of add_step calls so far

    @property
    def capacity_per_env(self) -> int:
        return self.frames.shape[0]

    @property
    def num_envs(self) -> int:
        return self.frames.shape[1]

    @property
    def episode_slots_per_env(self) -> int:
        return self.goal_latents.shape[0]


def init_replay_buffer(config: ReplayConfig) -> ReplayBuffer:
    """Empty buffer (all slots unwritten)."""
    rows, envs, episodes = config.capacity_per_env, config.num_envs, config.episode_slots_per_env
    observation_dtype = jnp.dtype(config.observation_dtype)
    return ReplayBuffer(
        frames=jnp.zeros((rows, envs) + tuple(config.image_shape), observation_dtype),
        actions=jnp.zeros((rows, envs, config.action_dim), jnp.float32),
        latents=jnp.zeros((rows, envs, config.latent_dim), jnp.float32),
        latent_log_vars=jnp.zeros((rows, envs, config.latent_dim), jnp.float32),
        goal_latents=jnp.zeros((episodes, envs, config.latent_dim), jnp.float32),
        goal_observations=jnp.zeros((episodes, envs) + tuple(config.image_shape), observation_dtype),
        episode_ids=jnp.full((rows, envs), -1, jnp.int32),
        time_in_episode=jnp.full((rows, envs), -1, jnp.int32),
        has_successor=jnp.zeros((rows, envs), bool),
        scored=jnp.zeros((rows, envs), bool),
        current_episode_ids=jnp.full((envs,), -1, jnp.int32),
        current_time_in_episode=jnp.full((envs,), -1, jnp.int32),
        steps_written=jnp.zeros((), jnp.int32),
    )


def replay_memory_bytes(buffer_or_config) -> int:
    """Bytes held by the buffer's arrays (works on a ReplayConfig without allocating)."""
    if isinstance(buffer_or_config, ReplayConfig):
        config = buffer_or_config
        buffer_or_config = jax.eval_shape(lambda: init_replay_buffer(config))
    return int(sum(math.prod(leaf.shape) * np.dtype(leaf.dtype).itemsize
                   for leaf in jax.tree.leaves(buffer_or_config)))


def add_step(
    buffer: ReplayBuffer,
    frames: jax.Array,
    actions: jax.Array,
    latents: jax.Array,
    goal_latents: jax.Array,
    goal_observations: jax.Array,
    episode_starts: jax.Array,
) -> ReplayBuffer:
    """Write one environment step of all E envs into row steps_written % C.

    Args:
      frames: [E, *O] (uint8 images), the observation of each env at this step.
      actions: [E, A] float32, the action taken from this frame (ignored on final frames).
      latents: [E, Z] float32, encoder means of the frames.
      goal_latents: [E, Z] float32, the goal each env pursues in this episode.
      goal_observations: [E, *O], that goal's observation (what `refresh_latents` encodes).
      episode_starts: [E] bool, True where this frame is the first of a new episode.
    The goal is stored once per episode, at its first frame (the values passed on the
    other frames are ignored): an episode has one goal.
    """
    if frames.dtype != buffer.frames.dtype or frames.shape != buffer.frames.shape[1:]:
        raise ValueError(f"frames: {frames.shape} {frames.dtype} must be {buffer.frames.shape[1:]} {buffer.frames.dtype}")
    if goal_observations.dtype != buffer.frames.dtype or goal_observations.shape != buffer.frames.shape[1:]:
        raise ValueError(f"goal_observations: {goal_observations.shape} {goal_observations.dtype} must be "
                         f"{buffer.frames.shape[1:]} {buffer.frames.dtype}")
    for name, value, target in (
        ("actions", actions, buffer.actions),
        ("latents", latents, buffer.latents),
        ("goal_latents", goal_latents, buffer.goal_latents),
    ):
        if value.shape != target.shape[1:]:
            raise ValueError(f"{name}.shape={value.shape} must be {target.shape[1:]}")
    if episode_starts.shape != (buffer.num_envs,):
        raise ValueError(f"episode_starts.shape={episode_starts.shape} must be ({buffer.num_envs},)")

    rows = buffer.capacity_per_env
    row = buffer.steps_written % rows
    previous_row = (row - 1) % rows
    starts = episode_starts.astype(bool) | (buffer.steps_written == 0)
    episode_ids = jnp.where(starts, buffer.current_episode_ids + 1, buffer.current_episode_ids)
    times = jnp.where(starts, 0, buffer.current_time_in_episode + 1).astype(jnp.int32)
    # The previous row is the newest frame of each env; it gains a successor unless an episode starts here.
    has_successor = buffer.has_successor.at[previous_row].set(
        jnp.where(buffer.steps_written > 0, ~starts, buffer.has_successor[previous_row])
    )
    has_successor = has_successor.at[row].set(False)
    envs = jnp.arange(buffer.num_envs)
    episode_slots = episode_ids % buffer.episode_slots_per_env

    def write_goal(stored, new):  # stored [G, E, ...], new [E, ...]: only where an episode starts
        current = stored[episode_slots, envs]
        mask = starts.reshape(starts.shape + (1,) * (new.ndim - 1))
        return stored.at[episode_slots, envs].set(jnp.where(mask, new.astype(stored.dtype), current))

    return buffer.replace(
        frames=buffer.frames.at[row].set(frames),
        actions=buffer.actions.at[row].set(actions.astype(jnp.float32)),
        latents=buffer.latents.at[row].set(latents.astype(jnp.float32)),
        goal_latents=write_goal(buffer.goal_latents, goal_latents),
        goal_observations=write_goal(buffer.goal_observations, goal_observations),
        episode_ids=buffer.episode_ids.at[row].set(episode_ids),
        time_in_episode=buffer.time_in_episode.at[row].set(times),
        has_successor=has_successor,
        scored=buffer.scored.at[row].set(False),
        current_episode_ids=episode_ids,
        current_time_in_episode=times,
        steps_written=buffer.steps_written + 1,
    )


def rollout_goal_latents(buffer: ReplayBuffer, rows: jax.Array, envs: jax.Array) -> jax.Array:
    """[B, Z]: the goal latent of the episode each slot (rows [B], envs [B]) belongs to."""
    return buffer.goal_latents[buffer.episode_ids[rows, envs] % buffer.episode_slots_per_env, envs]


# ----------------------------------------------------------------------------- flat views


def rows_written(buffer: ReplayBuffer) -> jax.Array:
    """[] int32: rows holding data, min(steps_written, C)."""
    return jnp.minimum(buffer.steps_written, buffer.capacity_per_env)


def written_mask(buffer: ReplayBuffer) -> jax.Array:
    """[C, E] bool: slots holding data (rows < `rows_written`)."""
    row_ids = jnp.arange(buffer.capacity_per_env)
    return jnp.broadcast_to((row_ids < rows_written(buffer))[:, None], buffer.scored.shape)


def flat_frames(buffer: ReplayBuffer) -> jax.Array:
    """[N = C·E, 48, 48, 3] uint8 view, flat index n = row · E + env."""
    return buffer.frames.reshape((-1,) + buffer.frames.shape[2:])


def flat_latents(buffer: ReplayBuffer) -> jax.Array:
    """[N, Z] float32, same order as `flat_frames`."""
    return buffer.latents.reshape(-1, buffer.latents.shape[-1])


def skew_valid_mask(buffer: ReplayBuffer) -> jax.Array:
    """[N] bool: slots that may receive skew weight (scored at the last refresh)."""
    return buffer.scored.reshape(-1)


def num_transitions(buffer: ReplayBuffer) -> jax.Array:
    """[] int32: slots with a successor, i.e. sampleable RL transitions."""
    return jnp.sum(buffer.has_successor).astype(jnp.int32)


def num_written_slots(buffer: ReplayBuffer) -> jax.Array:
    """[] int32: written flat slots; they are the prefix [0, n) of the `flat_frames` order
    (rows fill in order, every env at once, so written rows · E)."""
    return (rows_written(buffer) * buffer.num_envs).astype(jnp.int32)


def map_written_slots(
    buffer: ReplayBuffer,
    chunk_fn: Callable[[jax.Array, jax.Array], jax.Array],
    chunk_size: int,
    initial: jax.Array,
) -> jax.Array:
    """Apply `chunk_fn` to the written flat slots only, one chunk at a time.

    chunk_fn: (frames [c, 48, 48, 3] uint8, start [] int32) -> [c, ...], c = min(chunk_size, N);
      `start` is the flat index of the chunk's first frame (use it to derive per-chunk keys).
    initial: [N, ...], the result in slots that are not written.
    Returns [N, ...]: chunk_fn's output on every slot n < `num_written_slots(buffer)`.

    A `fori_loop` over ceil(n_written / c) chunks (a dynamic trip count), so a half-full
    buffer costs half a full one: on the paper's Door run (85K steps into a 100K buffer)
    this skips ~57% of the density and encoder work of all refreshes. The last chunk's
    start is clamped to N - c, so it may recompute a few slots of the previous chunk
    (their values are overwritten by the later chunk). Only one chunk is live at a time.
    """
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size!r} must be a Python int >= 1")
    frames = flat_frames(buffer)
    num_slots = frames.shape[0]
    if initial.shape[0] != num_slots:
        raise ValueError(f"initial.shape={initial.shape} must start with N={num_slots} (the flat slots)")
    size = min(chunk_size, num_slots)
    num_written = num_written_slots(buffer)
    num_chunks = (num_written + size - 1) // size

    def one_chunk(index, result):
        start = jnp.minimum(index * size, num_slots - size).astype(jnp.int32)
        chunk = jax.lax.dynamic_slice_in_dim(frames, start, size)
        values = chunk_fn(chunk, start).astype(result.dtype)
        if values.shape != (size,) + result.shape[1:]:
            raise ValueError(f"chunk_fn returned shape {values.shape} for a chunk of {size} frames, "
                             f"expected {(size,) + result.shape[1:]}")
        written = (start + jnp.arange(size)) < num_written  # the chunk's tail may be unwritten
        written = written.reshape((size,) + (1,) * (values.ndim - 1))
        values = jnp.where(written, values, jax.lax.dynamic_slice_in_dim(result, start, size))
        return jax.lax.dynamic_update_slice_in_dim(result, values, start, axis=0)

    return jax.lax.fori_loop(0, num_chunks, one_chunk, initial)


def refresh_latents(
    buffer: ReplayBuffer, encode_fn: Callable[[jax.Array], jax.Array], chunk_size: int = 1024,
    with_log_vars: bool = False,
) -> ReplayBuffer:
    """Re-encode every written slot's frame and every episode's goal observation, and mark
    the written slots as scored.

    encode_fn: [b, *O] -> [b, Z] (e.g. the VAE's encode_mean with params bound), or with
      `with_log_vars` [b, *O] -> (mean [b, Z], log_var [b, Z]) (the posterior): the means
      become the latents and the log-variances `latent_log_vars` (the goals keep the means).
    Frames: the written slots only, `chunk_size` at a time (`map_written_slots`); unwritten
    slots keep their latents (never read: they are neither scored nor sampled). Goals: all
    G·E episode slots (a few thousand at most: one per episode), in chunks of `chunk_size`;
    a slot no episode has used yet holds zeros and is never read.
    Compute the skew densities from the same frames at the same time: `scored` means
    "scored at this refresh".
    """
    latent_dim = buffer.latents.shape[-1]

    def posterior_chunk(frames):  # [c, *O] -> [c, 2, Z]: mean, log-variance (zeros without)
        encoded = encode_fn(frames)
        mean, log_var = encoded if with_log_vars else (encoded, jnp.zeros_like(encoded))
        if mean.shape[1:] != (latent_dim,) or log_var.shape != mean.shape:
            raise ValueError(f"encode_fn returned latents of shape {mean.shape[1:]} per frame (log-variances "
                             f"{log_var.shape[1:]}), expected ({latent_dim},)")
        return jnp.stack([mean, log_var], axis=1)

    initial = jnp.stack([flat_latents(buffer), buffer.latent_log_vars.reshape((-1, latent_dim))], axis=1)
    posterior = map_written_slots(buffer, lambda frames, start: posterior_chunk(frames), chunk_size, initial)
    goal_observations = buffer.goal_observations.reshape((-1,) + buffer.goal_observations.shape[2:])
    goal_latents = jax.lax.map(lambda obs: posterior_chunk(obs[None])[0, 0], goal_observations,
                               batch_size=min(chunk_size, goal_observations.shape[0]))
    return buffer.replace(latents=posterior[:, 0].reshape(buffer.latents.shape),
                          latent_log_vars=posterior[:, 1].reshape(buffer.latents.shape),
                          goal_latents=goal_latents.reshape(buffer.goal_latents.shape).astype(jnp.float32),
                          scored=written_mask(buffer))


def flat_latent_log_vars(buffer: ReplayBuffer) -> jax.Array:
    """[N, Z] float32 log-variances of the slots' posteriors at the last refresh (flat order)."""
    return buffer.latent_log_vars.reshape((-1, buffer.latent_log_vars.shape[-1]))


# ----------------------------------------------------------------------------- RL batches


class RLBatch(NamedTuple):
    """B relabelled latent transitions. z_*: [B, Z] float32; action [B, A]; reward [B];
    next_is_final [B] bool: z_next is its episode's last frame (it has no successor)."""

    z_obs: jax.Array
    action: jax.Array
    z_next: jax.Array
    z_goal: jax.Array
    reward: jax.Array
    next_is_final: jax.Array


def sample_transition_slots(buffer: ReplayBuffer, rng: jax.Array, batch_size: int) -> tuple[jax.Array, jax.Array]:
    """(rows [B] int32, envs [B] int32) uniform over slots with a successor.

    O(N) cumulative count plus O(B log N) search. The buffer must hold at least one
    transition (check `num_transitions` on the host before the first update).
    """
    counts = jnp.cumsum(buffer.has_successor.reshape(-1).astype(jnp.float32))  # exact below 2^24 slots
    flat = sample_indices(rng, counts, batch_size)
    return flat // buffer.num_envs, flat % buffer.num_envs


def episode_end_offsets(buffer: ReplayBuffer, rows: jax.Array, envs: jax.Array) -> jax.Array:
    """[B] int32: largest k such that row (rows + k) % C of the same env is in the same
    episode and written (k = 0 for the newest frame of an episode)."""
    capacity_per_env = buffer.capacity_per_env
    newest_row = (buffer.steps_written - 1) % capacity_per_env
    max_offsets = (newest_row - rows) % capacity_per_env  # the newest written row bounds everything
    episode_of_slot = buffer.episode_ids[rows, envs]

    def in_same_episode(offsets):
        return buffer.episode_ids[(rows + offsets) % capacity_per_env, envs] == episode_of_slot

    def bisect(_, bounds):  # invariant: in_same_episode(low) holds; answer in [low, high]
        low, high = bounds
        middle = (low + high + 1) // 2
        keep = in_same_episode(middle)
        return jnp.where(keep, middle, low), jnp.where(keep, high, middle - 1)

    num_iterations = max(1, int(math.ceil(math.log2(capacity_per_env))) + 1)
    low, _ = jax.lax.fori_loop(0, num_iterations, bisect, (jnp.zeros_like(rows), max_offsets))
    return low.astype(jnp.int32)


def sample_future_goal_rows(buffer: ReplayBuffer, rng: jax.Array, rows: jax.Array, envs: jax.Array) -> jax.Array:
    """[B] int32 rows of future frames, uniform over t+1 … end of the episode (inclusive).
    Requires every (row, env) to have a successor (end offset >= 1)."""
    end_offsets = jnp.maximum(episode_end_offsets(buffer, rows, envs), 1)
    uniforms = jax.random.uniform(rng, rows.shape)
    offsets = jnp.minimum(1 + jnp.floor(uniforms * end_offsets).astype(jnp.int32), end_offsets)
    return (rows + offsets) % buffer.capacity_per_env


def sample_rl_batch(
    buffer: ReplayBuffer,
    rng: jax.Array,
    batch_size: int,
    sampled_goal_latents: jax.Array | Callable[[jax.Array, int], jax.Array],
    fractions=RELEASE_RELABEL_FRACTIONS,
) -> RLBatch:
    """A relabelled batch of B transitions (module docstring).

    sampled_goal_latents: [B, Z] array, or a function (rng, B) -> [B, Z]; row i is used
      for batch row i when i is in the sampled section [n_rollout, n_rollout + n_sampled),
      and ignored elsewhere.
    fractions: (rollout, sampled, future), static.
    """
    n_rollout, n_sampled, _ = relabel_counts(batch_size, fractions)
    transition_key, goal_key, future_key = jax.random.split(rng, 3)
    rows, envs = sample_transition_slots(buffer, transition_key, batch_size)
    next_rows = (rows + 1) % buffer.capacity_per_env
    if callable(sampled_goal_latents):
        sampled_goal_latents = sampled_goal_latents(goal_key, batch_size)
    if sampled_goal_latents.shape != (batch_size, buffer.latents.shape[-1]):
        raise ValueError(f"sampled_goal_latents.shape={sampled_goal_latents.shape} must be "
                         f"({batch_size}, {buffer.latents.shape[-1]})")

    z_obs = buffer.latents[rows, envs]
    z_next = buffer.latents[next_rows, envs]
    z_future = buffer.latents[sample_future_goal_rows(buffer, future_key, rows, envs), envs]
    positions = jnp.arange(batch_size)[:, None]
    z_goal = jnp.where(
        positions < n_rollout,
        rollout_goal_latents(buffer, rows, envs),
        jnp.where(positions < n_rollout + n_sampled, sampled_goal_latents.astype(jnp.float32), z_future),
    )
    reward = -jnp.linalg.norm(z_goal - z_next, axis=-1)
    return RLBatch(z_obs=z_obs, action=buffer.actions[rows, envs], z_next=z_next, z_goal=z_goal, reward=reward,
                   next_is_final=~buffer.has_successor[next_rows, envs])
