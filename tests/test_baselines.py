"""The comparison methods' mechanisms (skewfit_jax/baselines/), one property each that fails
if the mechanism is wrong. The methods end to end through the Door command: tests/test_methods.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skewfit_jax.baselines import count_bonus, diverse_goals, discern_reward, goal_gan, icm

LATENT_DIM = 16


# ----------------------------------------------------------------------------- #Exploration


def test_a_latent_written_n_times_gets_bonus_beta_over_root_n_and_a_sign_pattern_shares_its_count():
    rng = np.random.default_rng(0)
    config = count_bonus.CountConfig()
    projection = count_bonus.init_projection(jax.random.PRNGKey(0), config.bits, LATENT_DIM)
    distinct = rng.normal(size=(5, LATENT_DIM)).astype(np.float32)
    codes = np.asarray(count_bonus.hash_codes(projection, jnp.asarray(distinct)))
    assert len(set(codes.tolist())) == 5  # five sign patterns (a failure here is a bad draw, not a bug)
    repeats = [1, 2, 3, 7, 16]
    latents = np.concatenate([np.repeat(distinct[i:i + 1], n, axis=0) for i, n in enumerate(repeats)])
    unwritten = rng.normal(size=(9, LATENT_DIM)).astype(np.float32)  # slots not written count for nothing
    all_latents = jnp.asarray(np.concatenate([latents, unwritten]))
    written = jnp.asarray([True] * len(latents) + [False] * len(unwritten))
    counts = count_bonus.buffer_counts(projection, all_latents, written)
    assert int(jnp.sum(counts)) == sum(repeats)
    bonus = np.asarray(count_bonus.count_bonus(projection, counts, jnp.asarray(distinct), config.scale))
    np.testing.assert_allclose(bonus, config.scale / np.sqrt(repeats), rtol=1e-6)
    # A latent with the same signs of A z (here: the same direction, scaled) shares the count.
    scaled = jnp.asarray(distinct[3:4] * 2.5)
    assert int(count_bonus.hash_codes(projection, scaled)[0]) == codes[3]
    np.testing.assert_allclose(count_bonus.count_bonus(projection, counts, scaled, config.scale),
                               config.scale / np.sqrt(7), rtol=1e-6)
    # A code never written: the bonus of a count of one.
    assert float(count_bonus.count_bonus(projection, counts, -jnp.asarray(distinct[4:5]), 1.0)[0]) == 1.0


# ----------------------------------------------------------------------------- ICM


def test_icm_forward_error_falls_on_a_repeated_transition_and_stays_high_on_a_held_out_one():
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    action_dim = 3
    state = icm.init_icm(keys[0], LATENT_DIM, action_dim, icm.ICMConfig())
    z, z_next = jax.random.normal(keys[1], (2, 64, LATENT_DIM))
    action = jnp.tanh(jax.random.normal(keys[2], (64, action_dim)))
    held_z, held_next = 3.0 * jax.random.normal(keys[3], (2, 64, LATENT_DIM))
    update = jax.jit(icm.icm_update)
    before_seen = float(jnp.mean(icm.intrinsic_reward(state, z, action, z_next)))
    for _ in range(300):
        state, metrics = update(state, z, action, z_next)
    seen = float(jnp.mean(icm.intrinsic_reward(state, z, action, z_next)))
    held_out = float(jnp.mean(icm.intrinsic_reward(state, held_z, action, held_next)))
    assert seen < 0.1 * before_seen, (before_seen, seen)
    assert held_out > 10 * seen, (seen, held_out)
    assert float(metrics["icm_inverse_loss"]) < 0.05  # the inverse model learned the repeated actions


# ----------------------------------------------------------------------------- DISCERN's goal buffer


def _fill(config, latents):
    buffer = diverse_goals.init_goal_buffer(config.size, LATENT_DIM, (2,), jnp.float32)
    observations = jnp.zeros((latents.shape[0], 2), jnp.float32)
    return diverse_goals.consider_all(buffer, latents, observations, jax.random.PRNGKey(0), config)


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_the_goal_buffer_never_loses_diversity_without_non_diverse_replacements(seed):
    config = diverse_goals.GoalBufferConfig(size=16, p_replace=1.0, p_add_non_diverse=0.0)
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    buffer = _fill(config, jax.random.normal(keys[0], (16, LATENT_DIM)))
    assert int(buffer.count) == 16  # filling appends every candidate
    consider = jax.jit(lambda b, latent, key: diverse_goals.consider(b, latent, jnp.zeros((2,)), key, config))
    candidates = jax.random.normal(keys[1], (40, LATENT_DIM)) * jax.random.uniform(keys[2], (40, 1), maxval=3.0)
    total = float(diverse_goals.total_pairwise_distance(buffer))
    replaced = 0
    for i in range(40):
        new = consider(buffer, candidates[i], jax.random.fold_in(keys[2], i))
        new_total = float(diverse_goals.total_pairwise_distance(new))
        assert new_total >= total - 1e-3 * total, (i, total, new_total)
        replaced += int(not np.array_equal(np.asarray(new.latents), np.asarray(buffer.latents)))
        buffer, total = new, new_total
    assert replaced > 0  # the rule did replace (far candidates)


def test_the_goal_buffer_replaces_anyway_at_p_add_non_diverse_one_and_samples_only_held_entries():
    config = diverse_goals.GoalBufferConfig(size=8, p_replace=1.0, p_add_non_diverse=1.0)
    buffer = _fill(config, jnp.ones((8, LATENT_DIM)) * jnp.arange(8.0)[:, None])
    near = diverse_goals.consider(buffer, jnp.full((LATENT_DIM,), 3.5), jnp.zeros((2,)), jax.random.PRNGKey(3), config)
    assert int(jnp.sum(jnp.all(near.latents == 3.5, axis=-1))) == 1  # an inner candidate replaced an entry
    never = diverse_goals.GoalBufferConfig(size=8, p_replace=0.0)
    assert np.array_equal(np.asarray(diverse_goals.consider(buffer, jnp.full((LATENT_DIM,), 99.0), jnp.zeros((2,)),
                                                            jax.random.PRNGKey(3), never).latents),
                          np.asarray(buffer.latents))
    half = _fill(diverse_goals.GoalBufferConfig(size=8), jnp.ones((3, LATENT_DIM)) * jnp.arange(1.0, 4.0)[:, None])
    latents, _ = diverse_goals.sample_goals(half, jax.random.PRNGKey(4), 300)
    assert set(np.unique(np.asarray(latents[:, 0])).tolist()) == {1.0, 2.0, 3.0}


# ----------------------------------------------------------------------------- DISCERN's reward


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), scale=st.floats(0.01, 100.0))
def test_discern_reward_is_one_at_the_goal_and_in_zero_one_always(seed, scale):
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    state = discern_reward.init_discern(keys[0], LATENT_DIM, discern_reward.DiscernConfig())
    z, g = scale * jax.random.normal(keys[1], (2, 32, LATENT_DIM))
    reward = np.asarray(discern_reward.discern_reward(state, z, g))
    assert np.all((reward >= 0.0) & (reward <= 1.0))
    np.testing.assert_allclose(discern_reward.discern_reward(state, g, g), 1.0, atol=1e-5)


def test_discern_embedding_learns_to_pick_the_true_goal_among_decoys():
    config = discern_reward.DiscernConfig(decoys=7, inverse_temperature=8.0)
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    state = discern_reward.init_discern(keys[0], LATENT_DIM, config)
    goals = jax.random.normal(keys[1], (64, LATENT_DIM))
    finals = goals + 0.1 * jax.random.normal(keys[2], goals.shape)  # episodes that ended near their goal
    update = jax.jit(discern_reward.discern_update)
    for i in range(200):
        decoys = jax.random.normal(jax.random.fold_in(keys[2], i), (config.decoys, LATENT_DIM))
        state, metrics = update(state, finals, goals, decoys)
    assert float(metrics["discern_accuracy"]) > 0.95
    assert float(jnp.mean(discern_reward.discern_reward(state, finals, goals))) > 0.8
    assert float(jnp.mean(discern_reward.discern_reward(state, finals, jnp.roll(goals, 1, axis=0)))) < 0.3


# ----------------------------------------------------------------------------- AutoGoal GAN


@settings(max_examples=50, deadline=None)
@given(attempts=st.lists(st.integers(0, 12), min_size=1, max_size=30), data=st.data())
def test_gan_labels_are_one_exactly_inside_r_min_r_max(attempts, data):
    successes = [data.draw(st.integers(0, n)) for n in attempts]
    config = goal_gan.GoalGANConfig()
    labels, tried = goal_gan.intermediate_difficulty_labels(jnp.asarray(attempts, jnp.float32),
                                                            jnp.asarray(successes, jnp.float32),
                                                            config.r_min, config.r_max)
    for n, k, label, was_tried in zip(attempts, successes, np.asarray(labels), np.asarray(tried)):
        assert bool(was_tried) == (n > 0)
        assert label == float(n > 0 and config.r_min <= k / n <= config.r_max), (n, k, label)


def test_gan_counts_episodes_by_goal_and_its_discriminator_separates_good_from_bad_goals():
    config = goal_gan.GoalGANConfig(gan_goals=4, replayed_goals=2, gan_steps=300)
    offsets = 0.01 * jnp.arange(6.0)[:, None]  # distinct entries, the good ones 0.04 apart at most
    goals = jnp.concatenate([jnp.full((3, LATENT_DIM), 2.0), jnp.full((3, LATENT_DIM), -2.0)]) + offsets
    state = goal_gan.init_goal_gan(jax.random.PRNGKey(0), config, goals, jnp.zeros((6, 2), jnp.float32))
    # Episodes: goal 0 twice (one success), goal 4 once (a failure); a success is a final latent within 1.
    pursued = goals[jnp.asarray([0, 0, 4])]
    finals = pursued + jnp.asarray([0.1, 5.0, 5.0])[:, None]
    counted = goal_gan.record_episodes(state, pursued, finals, config.success_threshold)
    np.testing.assert_array_equal(counted.attempts, [2, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(counted.successes, [1, 0, 0, 0, 0, 0])
    labels = jnp.asarray([1.0, 1, 1, 0, 0, 0])
    _, discriminator = goal_gan._networks(config, LATENT_DIM)
    # The adversarial game amplifies rounding: the margin between the good goals' lowest score
    # and the bad goals' highest is 0.4-1.3 over initialisations and XLA builds. Each of three
    # trained discriminators must beat 0.25; untrained ones give -1.4 to 1.6.
    starts = [state] + [goal_gan.init_goal_gan(jax.random.PRNGKey(k), config, goals, jnp.zeros((6, 2), jnp.float32))
                        for k in (1, 2)]
    trained_gans = [goal_gan.train_gan(start, config, labels, jnp.ones(6), jax.random.PRNGKey(k + 1))[0]
                    for k, start in enumerate(starts)]
    for init_key, trained in enumerate(trained_gans):
        scores = discriminator.apply(trained.discriminator, goals)[:, 0]
        assert float(jnp.min(scores[:3])) > float(jnp.max(scores[3:])) + 0.25, (init_key, scores)
    trained = trained_gans[0]
    kept = goal_gan.keep_good_goals(trained, config, labels)
    assert int(kept.old_count) == 1  # three good goals within 0.3: the first joins, the others are too close
    decode = lambda z: jnp.zeros((z.shape[0], 2), jnp.float32)  # noqa: E731
    fresh = goal_gan.new_goal_set(kept, config, decode, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(fresh.goals[config.gan_goals:], np.broadcast_to(goals[0], (2, LATENT_DIM)))  # old
    assert float(jnp.sum(fresh.attempts)) == 0.0


# ----------------------------------------------------------------------------- in the learner


def _pointmass_trainer(**changes):
    from envs_mjx.pointmass_env import PointMassEnv
    from skewfit_jax import learner, observation_models
    from skewfit_jax import learner_config as lc
    from skewfit_jax.sac import SACConfig

    env = PointMassEnv()
    config = lc.LearnerConfig(
        num_envs=2, episode_length=25, episodes_per_iteration=2, iterations_per_evaluation=3, replay_capacity=2600,
        sac_batch_size=64, sac_updates_per_env_step=1, sac_updates_per_block=50, min_env_steps_before_training=200,
        vae_batch_size=64, vae_schedule=lc.VAESchedule(epoch_env_steps=100, mle_epochs=2, mle_batches=20,
                                                       skew_batches=10),
        num_eval_envs=4, **changes)
    return learner.make_train(config, env, observation_models.make_state_observation_model(),
                              SACConfig(policy_hidden_sizes=(32, 32), q_hidden_sizes=(32, 32)),
                              env.eval_goal_set(jax.random.PRNGKey(7), 16), [0.0])


@pytest.mark.parametrize("changes", [
    dict(goal_source="diverse_buffer", relabel_goal_source="exploration", reward="discern",
         exploration_bonus="count", goal_buffer=diverse_goals.GoalBufferConfig(size=64)),
    dict(goal_source="goal_gan", exploration_bonus="icm",
         goal_gan=goal_gan.GoalGANConfig(gan_goals=4, replayed_goals=2, iterations_per_goal_set=2, gan_steps=20)),
], ids=["discern+count", "goal_gan+icm"])
def test_the_methods_state_trains_in_the_learner_and_resumes_bit_for_bit(tmp_path, changes):
    """Three chunks straight against one, a checkpoint and two more: the same carry and rows
    bit for bit; the methods' state moved (the goal buffer filled, the embedding, ICM and the
    GAN trained, label rounds drew new goal sets), and their metrics are in the rows."""
    from skewfit_jax import checkpoint
    from tree_compare import assert_trees_equal

    trainer = _pointmass_trainer(**changes)
    start = trainer.init(jax.random.PRNGKey(0), 1)
    initial = jax.device_get(start.runs.baseline)
    straight, rows = start, []
    for _ in range(3):
        straight, outputs = trainer.run_chunk(straight)
        rows.append(jax.device_get(outputs))
    resumed, _ = trainer.run_chunk(trainer.init(jax.random.PRNGKey(0), 1))
    checkpoint.save_checkpoint(tmp_path, 1, resumed, {})
    target = jax.eval_shape(lambda key: trainer.init(key, 1), jax.random.PRNGKey(0))
    restored, _ = checkpoint.restore_checkpoint(tmp_path, 1, target)
    for expected in rows[1:]:
        restored, outputs = trainer.run_chunk(restored)
        assert_trees_equal(jax.device_get(outputs), expected)
    assert_trees_equal(restored, straight)

    final, metrics = jax.device_get(straight.runs.baseline), rows[-1].iteration_metrics
    moved = lambda a, b: not all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))  # noqa: E731
    if "goal_buffer" in final:
        assert int(final["goal_buffer"].count[0, 0]) == 64  # 9 iterations of 204 frames filled 64 entries
        np.testing.assert_array_equal(final["goal_buffer"].latents, final["goal_buffer"].observations)  # identity encoder
        assert moved(final["discern"].params, initial["discern"].params)
        assert np.all(np.isfinite(metrics["sac_discern_accuracy"])) and np.all(metrics["sac_exploration_bonus"] >= 0)
    else:
        assert moved(final["icm"].params, initial["icm"].params)
        assert moved(final["goal_gan"].discriminator, initial["goal_gan"].discriminator)
        assert not np.array_equal(final["goal_gan"].goals, initial["goal_gan"].goals)  # new goal sets were drawn
        flags = np.asarray(rows[-1].phase_flags["gan"])
        assert flags.any() and not flags.all()  # label rounds every other iteration
        assert np.all(np.isfinite(metrics["gan_good_fraction"])) and np.all(metrics["sac_icm_forward_loss"] > 0)
