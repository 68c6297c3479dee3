"""Ring replay buffer of uint8 frames and relabelled RL batches (docs/settings.md, 'Skew weights', 'Relabelling').

The test buffers store latent = (env, episode, time) so every sampled latent says exactly
which slot it came from: the relabelling checks read the batch, not the implementation.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from skewfit_jax.replay import (
    RELEASE_RELABEL_FRACTIONS,
    ReplayConfig,
    add_step,
    flat_frames,
    init_replay_buffer,
    map_written_slots,
    num_transitions,
    num_written_slots,
    refresh_latents,
    relabel_counts,
    replay_memory_bytes,
    sample_rl_batch,
    skew_valid_mask,
    written_mask,
)

NUM_ENVS, ROWS, ACTION_DIM, LATENT_DIM = 2, 8, 2, 3
CONFIG = ReplayConfig(capacity=NUM_ENVS * ROWS, num_envs=NUM_ENVS, action_dim=ACTION_DIM, latent_dim=LATENT_DIM)
ROLLOUT_GOAL_MARKER = -100.0  # rollout goal latents are (-100, episode, 0): written at the episode's first frame
SAMPLED_GOAL_MARKER = -200.0  # caller-sampled goal latents are (-200, row, 0)

add = jax.jit(add_step)
sample = jax.jit(sample_rl_batch, static_argnames=("batch_size", "fractions"))


def episode_schedule(frames_per_episode: list[int], num_steps: int) -> list[tuple[int, int]]:
    """(episode, time) of each step for episodes of the given lengths (cycled)."""
    steps, episode, time = [], 0, 0
    while len(steps) < num_steps:
        steps.append((episode, time))
        time += 1
        if time == frames_per_episode[episode % len(frames_per_episode)]:
            episode, time = episode + 1, 0
    return steps


def test_frame(env: int, episode: int, time: int) -> np.ndarray:
    """[48, 48, 3] uint8 with pseudo-random bytes seeded by the slot's identity."""
    return np.random.RandomState(1000 * env + 31 * episode + time).randint(0, 256, (48, 48, 3)).astype(np.uint8)


test_frame.__test__ = False  # a helper, not a test


def goal_frame(env: int, episode: int) -> np.ndarray:
    """[48, 48, 3] uint8: the goal observation of (env, episode)."""
    return test_frame(env, episode, 977)


def fill(frames_per_episode_by_env: list[list[int]], num_steps: int):
    """Write num_steps steps; returns (buffer, schedules[env][step] = (episode, time))."""
    schedules = [episode_schedule(lengths, num_steps) for lengths in frames_per_episode_by_env]
    buffer = init_replay_buffer(CONFIG)
    for step in range(num_steps):
        ids = [(env, *schedules[env][step]) for env in range(NUM_ENVS)]
        buffer = add(
            buffer,
            jnp.asarray(np.stack([test_frame(*i) for i in ids])),
            jnp.asarray([[env + 0.5, time + 0.25] for env, _, time in ids], jnp.float32),
            jnp.asarray(ids, jnp.float32),
            jnp.asarray([[ROLLOUT_GOAL_MARKER, episode, time] for _, episode, time in ids], jnp.float32),
            jnp.asarray(np.stack([goal_frame(env, episode) for env, episode, _ in ids])),
            jnp.asarray([time == 0 for _, _, time in ids]),
        )
    return buffer, schedules


def stored_slots(schedules, num_steps: int) -> set[tuple[int, int, int]]:
    """(env, episode, time) of every slot still in the ring."""
    first = max(0, num_steps - ROWS)
    return {(env, *schedules[env][step]) for env in range(NUM_ENVS) for step in range(first, num_steps)}


def as_ids(latents) -> list[tuple[int, int, int]]:
    return [tuple(int(v) for v in row) for row in np.rint(np.asarray(latents))]


def sampled_goal_rows(batch_size: int) -> jnp.ndarray:
    return jnp.stack([jnp.full((batch_size,), SAMPLED_GOAL_MARKER), jnp.arange(batch_size, dtype=jnp.float32),
                      jnp.zeros((batch_size,))], axis=1)


# ----------------------------------------------------------------------------- storage


def test_uint8_frames_round_trip_and_flat_order():
    buffer, schedules = fill([[100], [3]], 5)
    assert buffer.frames.dtype == jnp.uint8 and buffer.frames.shape == (ROWS, NUM_ENVS, 48, 48, 3)
    flat = np.asarray(flat_frames(buffer))
    for row in range(5):
        for env in range(NUM_ENVS):
            expected = test_frame(env, *schedules[env][row])
            np.testing.assert_array_equal(np.asarray(buffer.frames[row, env]), expected)
            np.testing.assert_array_equal(flat[row * NUM_ENVS + env], expected)  # flat n = row·E + env


def test_ring_wraps_around_and_overwrites_the_oldest_row():
    num_steps = ROWS + 3  # one episode per env, longer than the ring
    buffer, _ = fill([[100], [100]], num_steps)
    assert int(buffer.steps_written) == num_steps
    times = np.asarray(buffer.time_in_episode)
    for row in range(ROWS):
        newest_step_in_row = max(s for s in range(num_steps) if s % ROWS == row)
        assert (times[row] == newest_step_in_row).all()
        np.testing.assert_array_equal(np.asarray(buffer.frames[row, 0]), test_frame(0, 0, newest_step_in_row))
    assert bool(written_mask(buffer).all())
    newest_row = (num_steps - 1) % ROWS
    successor = np.asarray(buffer.has_successor)
    assert not successor[newest_row].any() and successor.sum() == NUM_ENVS * (ROWS - 1)
    # Future goals of the oldest transition (t = 3) reach t = 10 at most, never the overwritten t < 3.
    batch = sample(buffer, jax.random.key(0), 256, sampled_goal_rows(256), fractions=(0.0, 0.0, 1.0))
    obs, goals = as_ids(batch.z_obs), as_ids(batch.z_goal)
    assert all(3 <= o[2] < g[2] <= num_steps - 1 for o, g in zip(obs, goals))
    assert any(o[2] == 3 for o in obs) and any(g[2] == num_steps - 1 for g in goals)


def test_episode_ids_times_and_successors():
    buffer, _ = fill([[2, 3], [1, 4]], 6)
    # env 0: episodes of 2, 3, 2 frames; env 1: 1, 4, 1 frames.
    np.testing.assert_array_equal(np.asarray(buffer.episode_ids[:6, 0]), [0, 0, 1, 1, 1, 2])
    np.testing.assert_array_equal(np.asarray(buffer.time_in_episode[:6, 0]), [0, 1, 0, 1, 2, 0])
    np.testing.assert_array_equal(np.asarray(buffer.has_successor[:6, 0]), [1, 0, 1, 1, 0, 0])
    np.testing.assert_array_equal(np.asarray(buffer.episode_ids[:6, 1]), [0, 1, 1, 1, 1, 2])
    np.testing.assert_array_equal(np.asarray(buffer.has_successor[:6, 1]), [0, 1, 1, 1, 0, 0])
    assert int(num_transitions(buffer)) == 3 + 3


def test_first_frame_always_starts_an_episode():
    buffer = init_replay_buffer(CONFIG)
    zeros = jnp.zeros((NUM_ENVS, LATENT_DIM))
    buffer = add(buffer, jnp.zeros((NUM_ENVS, 48, 48, 3), jnp.uint8), jnp.zeros((NUM_ENVS, ACTION_DIM)),
                 zeros, zeros, jnp.zeros((NUM_ENVS, 48, 48, 3), jnp.uint8), jnp.zeros((NUM_ENVS,), bool))
    assert (np.asarray(buffer.episode_ids[0]) == 0).all() and (np.asarray(buffer.time_in_episode[0]) == 0).all()
    assert not bool(buffer.has_successor.any())


def test_add_step_rejects_wrong_frames():
    buffer = init_replay_buffer(CONFIG)
    zeros = jnp.zeros((NUM_ENVS, LATENT_DIM))
    with pytest.raises(ValueError, match="uint8"):
        add_step(buffer, jnp.zeros((NUM_ENVS, 48, 48, 3), jnp.float32), jnp.zeros((NUM_ENVS, ACTION_DIM)),
                 zeros, zeros, jnp.zeros((NUM_ENVS, 48, 48, 3), jnp.uint8), jnp.ones((NUM_ENVS,), bool))
    with pytest.raises(ValueError, match="goal_observations"):
        add_step(buffer, jnp.zeros((NUM_ENVS, 48, 48, 3), jnp.uint8), jnp.zeros((NUM_ENVS, ACTION_DIM)),
                 zeros, zeros, jnp.zeros((NUM_ENVS, 24, 24, 3), jnp.uint8), jnp.ones((NUM_ENVS,), bool))


def test_memory_report():
    per_slot = 48 * 48 * 3 + 4 * ACTION_DIM + 4 * LATENT_DIM + 4 * LATENT_DIM + 4 + 4 + 1 + 1  # latents, log-vars
    per_episode = 48 * 48 * 3 + 4 * LATENT_DIM  # goal observation and latent
    expected = NUM_ENVS * ROWS * per_slot + NUM_ENVS * (ROWS + 2) * per_episode + NUM_ENVS * (4 + 4) + 4
    assert replay_memory_bytes(CONFIG) == expected
    assert replay_memory_bytes(init_replay_buffer(CONFIG)) == expected
    # The Pusher paper layout: 10 envs, episodes of 51 frames -> 10,000 // 51 + 2 = 198 goal slots per env.
    paper = ReplayConfig(capacity=100_000, num_envs=10, action_dim=2, latent_dim=4, min_episode_frames=51)
    assert replay_memory_bytes(paper) == (100_000 * (6912 + 8 + 16 + 16 + 10) + 10 * 198 * (6912 + 16)
                                          + 10 * 8 + 4)


def test_config_errors_name_field_and_value():
    with pytest.raises(ValueError, match=r"capacity=10 must be a multiple of num_envs=3"):
        ReplayConfig(capacity=10, num_envs=3)
    with pytest.raises(ValueError, match=r"latent_dim=0"):
        ReplayConfig(latent_dim=0)
    with pytest.raises(ValueError, match=r"capacity=4 must hold at least 2 rows"):
        ReplayConfig(capacity=4, num_envs=4)
    with pytest.raises(ValueError, match=r"fractions="):
        relabel_counts(8, (0.2, 0.5, 0.5))


def test_refresh_latents_reencodes_the_written_slots_and_marks_them_scored():
    buffer, _ = fill([[3], [100]], 5)
    buffer = buffer.replace(latents=jnp.full_like(buffer.latents, -7.0))  # stale values

    def channel_means(frames):  # [b, 48, 48, 3] uint8 -> [b, 3]
        return frames.astype(jnp.float32).mean(axis=(1, 2))

    refreshed = jax.jit(refresh_latents, static_argnames=("encode_fn", "chunk_size"))(
        buffer, channel_means, chunk_size=5)  # N = 16 = 3·5 + 1
    written = np.asarray(written_mask(buffer))
    np.testing.assert_allclose(np.asarray(refreshed.latents)[written],
                               np.asarray(buffer.frames.astype(jnp.float32).mean(axis=(2, 3)))[written], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(refreshed.latents)[~written], -7.0)  # unwritten: untouched
    np.testing.assert_array_equal(np.asarray(refreshed.scored), np.asarray(written_mask(buffer)))
    assert int(refreshed.scored.sum()) == 5 * NUM_ENVS
    # A step written after the refresh gets no skew weight until the next refresh.
    zeros = jnp.zeros((NUM_ENVS, LATENT_DIM))
    later = add(refreshed, jnp.zeros((NUM_ENVS, 48, 48, 3), jnp.uint8), jnp.zeros((NUM_ENVS, ACTION_DIM)),
                zeros, zeros, jnp.zeros((NUM_ENVS, 48, 48, 3), jnp.uint8), jnp.zeros((NUM_ENVS,), bool))
    mask = np.asarray(skew_valid_mask(later))
    assert mask.shape == (ROWS * NUM_ENVS,)
    assert mask[: 5 * NUM_ENVS].all() and not mask[5 * NUM_ENVS:].any()


@pytest.mark.parametrize("steps, chunk_size", [(0, 5), (1, 5), (5, 5), (5, 3), (5, 64), (ROWS, 5), (ROWS + 3, 5)])
def test_map_written_slots_visits_exactly_the_written_prefix(steps, chunk_size):
    """Every written slot gets chunk_fn's value (computed with its chunk's start), every
    unwritten one keeps `initial`, for partial and full rings and N not a multiple of c."""
    buffer, _ = fill([[3], [100]], steps)
    num_slots = ROWS * NUM_ENVS
    calls = jax.jit(lambda b: map_written_slots(
        b, lambda frames, start: start + jnp.arange(frames.shape[0], dtype=jnp.float32) + 0.5 * frames[:, 0, 0, 0],
        chunk_size, jnp.full((num_slots,), -1.0)))(buffer)
    frames = np.asarray(flat_frames(buffer))[:, 0, 0, 0].astype(np.float32)
    expected = np.where(np.asarray(written_mask(buffer)).reshape(-1), np.arange(num_slots) + 0.5 * frames, -1.0)
    assert int(num_written_slots(buffer)) == min(steps, ROWS) * NUM_ENVS
    np.testing.assert_array_equal(np.asarray(calls), expected)


@pytest.mark.parametrize("min_episode_frames", [1, 3])
def test_refresh_re_encodes_every_episode_goal_and_batches_read_the_new_latents(min_episode_frames):
    config = ReplayConfig(capacity=NUM_ENVS * ROWS, num_envs=NUM_ENVS, action_dim=ACTION_DIM, latent_dim=LATENT_DIM,
                          min_episode_frames=min_episode_frames)
    assert config.episode_slots_per_env == ROWS // min_episode_frames + 2
    lengths = [[3, 4], [5, 3]]  # >= 3 frames per episode
    num_steps = 3 * ROWS  # the ring wraps: goal slots are reused
    schedules = [episode_schedule(ls, num_steps) for ls in lengths]
    buffer = init_replay_buffer(config)
    for step in range(num_steps):
        ids = [(env, *schedules[env][step]) for env in range(NUM_ENVS)]
        buffer = add(buffer, jnp.asarray(np.stack([test_frame(*i) for i in ids])), jnp.zeros((NUM_ENVS, ACTION_DIM)),
                     jnp.asarray(ids, jnp.float32), jnp.full((NUM_ENVS, LATENT_DIM), ROLLOUT_GOAL_MARKER),
                     jnp.asarray(np.stack([goal_frame(env, episode) for env, episode, _ in ids])),
                     jnp.asarray([time == 0 for _, _, time in ids]))

    def channel_means(frames):  # a stand-in encoder: [b, 48, 48, 3] -> [b, 3]
        return frames.astype(jnp.float32).mean(axis=(1, 2))

    refreshed = refresh_latents(buffer, channel_means, chunk_size=4)
    # Every episode still in the ring: its goal latent is the encoder's value of its goal frame.
    for env, episode, _ in stored_slots(schedules, num_steps):
        slot = episode % config.episode_slots_per_env
        np.testing.assert_allclose(np.asarray(refreshed.goal_latents[slot, env]),
                                   goal_frame(env, episode).astype(np.float32).mean(axis=(0, 1)), rtol=1e-6)
    batch = sample(refreshed, jax.random.key(0), 256, jnp.zeros((256, LATENT_DIM)), fractions=(1.0, 0.0, 0.0))
    rows = np.asarray(batch.z_obs)  # channel means of the transition's frame: find its episode
    frames = np.asarray(flat_frames(refreshed)).astype(np.float32).mean(axis=(1, 2))
    episodes = np.asarray(refreshed.episode_ids).reshape(-1)
    for z_obs, z_goal in zip(rows, np.asarray(batch.z_goal)):
        slot = int(np.flatnonzero(np.all(np.isclose(frames, z_obs), axis=1))[0])
        env = slot % NUM_ENVS
        np.testing.assert_allclose(z_goal, goal_frame(env, int(episodes[slot])).astype(np.float32).mean(axis=(0, 1)),
                                   rtol=1e-6)


def test_overwriting_a_scored_slot_unscores_it():
    buffer, _ = fill([[100], [100]], ROWS + 2)  # full ring, next write goes to row 2
    refreshed = refresh_latents(buffer, lambda frames: frames.astype(jnp.float32).mean(axis=(1, 2)), chunk_size=16)
    assert bool(refreshed.scored.all())
    zeros = jnp.zeros((NUM_ENVS, LATENT_DIM))
    later = add(refreshed, jnp.zeros((NUM_ENVS, 48, 48, 3), jnp.uint8), jnp.zeros((NUM_ENVS, ACTION_DIM)),
                zeros, zeros, jnp.zeros((NUM_ENVS, 48, 48, 3), jnp.uint8), jnp.zeros((NUM_ENVS,), bool))
    scored = np.asarray(later.scored)
    assert not scored[2].any() and scored.sum() == (ROWS - 1) * NUM_ENVS


# ----------------------------------------------------------------------------- relabelling


def check_batch_against_ring(batch, schedules, num_steps, n_rollout, n_sampled):
    stored = stored_slots(schedules, num_steps)
    newest_time = {}
    for env, episode, time in stored:
        newest_time[(env, episode)] = max(time, newest_time.get((env, episode), -1))
    obs, nxt, goals = as_ids(batch.z_obs), as_ids(batch.z_next), as_ids(batch.z_goal)
    actions = np.asarray(batch.action)
    for i, ((env, episode, time), next_id, goal) in enumerate(zip(obs, nxt, goals)):
        assert (env, episode, time) in stored and next_id == (env, episode, time + 1) and next_id in stored
        np.testing.assert_allclose(actions[i], [env + 0.5, time + 0.25])
        if i < n_rollout:
            assert goal == (int(ROLLOUT_GOAL_MARKER), episode, 0)
        elif i < n_rollout + n_sampled:
            assert goal == (int(SAMPLED_GOAL_MARKER), i, 0)
        else:  # future: same env, same episode, strictly after t, still stored
            assert goal[:2] == (env, episode) and time < goal[2] <= newest_time[(env, episode)]
    expected_reward = -np.linalg.norm(np.asarray(batch.z_goal) - np.asarray(batch.z_next), axis=-1)
    np.testing.assert_allclose(np.asarray(batch.reward), expected_reward, rtol=1e-6)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    frames_per_episode_by_env=st.lists(st.lists(st.integers(1, 5), min_size=1, max_size=4),
                                       min_size=NUM_ENVS, max_size=NUM_ENVS),
    num_steps=st.integers(2, 3 * ROWS),
    seed=st.integers(0, 2**31 - 1),
)
def test_relabelling_never_crosses_episodes_or_reads_unwritten_slots(frames_per_episode_by_env, num_steps, seed):
    schedules = [episode_schedule(lengths, num_steps) for lengths in frames_per_episode_by_env]
    stored = stored_slots(schedules, num_steps)
    assume(any((env, episode, time + 1) in stored for env, episode, time in stored))  # >= 1 transition
    buffer, schedules = fill(frames_per_episode_by_env, num_steps)
    batch = sample(buffer, jax.random.key(seed), 64, sampled_goal_rows(64), fractions=(0.0, 0.0, 1.0))
    check_batch_against_ring(batch, schedules, num_steps, n_rollout=0, n_sampled=0)


def test_release_fractions_and_goal_sources():
    buffer, schedules = fill([[3, 5], [4]], ROWS + 5)
    batch_size = 20
    n_rollout, n_sampled, n_future = relabel_counts(batch_size, RELEASE_RELABEL_FRACTIONS)
    assert (n_rollout, n_sampled, n_future) == (4, 10, 6)
    batch = sample(buffer, jax.random.key(3), batch_size, sampled_goal_rows(batch_size),
                   fractions=RELEASE_RELABEL_FRACTIONS)
    check_batch_against_ring(batch, schedules, ROWS + 5, n_rollout, n_sampled)
    # A goal function (rng, B) -> [B, Z] is used the same way as an array.
    from_function = jax.jit(lambda buffer, rng: sample_rl_batch(
        buffer, rng, batch_size, lambda goal_rng, n: sampled_goal_rows(n), RELEASE_RELABEL_FRACTIONS))(
        buffer, jax.random.key(3))
    # Exact across the two programs: goals are gathered rows, chosen by integer draws.
    np.testing.assert_array_equal(np.asarray(from_function.z_goal), np.asarray(batch.z_goal))


@pytest.mark.parametrize("batch_size", [1, 7, 10, 1024])
def test_relabel_counts_sum_to_the_batch(batch_size):
    n_rollout, n_sampled, n_future = relabel_counts(batch_size, RELEASE_RELABEL_FRACTIONS)
    assert n_rollout + n_sampled + n_future == batch_size and min(n_rollout, n_sampled, n_future) >= 0
    assert n_sampled == math.floor(0.5 * batch_size) and n_future == math.floor(0.3 * batch_size)


def test_transitions_and_future_goals_are_uniform():
    # Both envs: one episode of 5 frames -> 8 transitions (t = 0..3 per env).
    buffer, _ = fill([[100], [100]], 5)
    batch_size = 4000
    batch = sample(buffer, jax.random.key(7), batch_size, sampled_goal_rows(batch_size), fractions=(0.0, 0.0, 1.0))
    obs, goals = np.rint(np.asarray(batch.z_obs)), np.rint(np.asarray(batch.z_goal))
    slot_counts = np.array([np.sum((obs[:, 0] == env) & (obs[:, 2] == t)) for env in range(2) for t in range(4)])
    assert slot_counts.sum() == batch_size
    np.testing.assert_allclose(slot_counts / batch_size, 1 / 8, atol=0.03)
    # Transitions at t = 0 have future goals uniform over t = 1..4 (end of the stored episode, inclusive).
    first = obs[:, 2] == 0
    goal_times = goals[first, 2]
    for t in range(1, 5):
        assert abs(np.mean(goal_times == t) - 0.25) < 0.07
    # The last transition (t = 3) can only take the last frame as a future goal.
    assert (goals[obs[:, 2] == 3, 2] == 4).all()


def test_her_fractions_relabel_four_fifths_of_a_batch_with_later_states_of_the_same_episode():
    """RIG + HER's fractions (experiments/runner/methods.py, k = 4): of a batch of 1024, 205
    keep the rollout goal, none is sampled, 819 (⌊0.8 · 1024⌋) carry a later state of their
    own episode."""
    from experiments.runner import methods

    fractions = methods.DEFINITIONS["her"].changes["relabel_fractions"]
    n_rollout, n_sampled, n_future = relabel_counts(1024, fractions)
    assert (n_rollout, n_sampled, n_future) == (205, 0, 819)
    buffer, schedules = fill([[3, 5], [4]], ROWS + 5)
    batch = sample(buffer, jax.random.key(5), 1024, sampled_goal_rows(1024), fractions=fractions)
    check_batch_against_ring(batch, schedules, ROWS + 5, n_rollout, n_sampled)
