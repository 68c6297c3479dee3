"""The comparison methods' mechanisms (skewfit_jax/baselines/), one property each that fails
if the mechanism is wrong. The methods end to end through the Door command: tests/test_methods.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tree_compare import assert_trees_equal

from skewfit_jax.baselines import count_bonus, discern_reward, diverse_goals, goal_gan, icm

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
    state = icm.init_icm(keys[0], LATENT_DIM, action_dim, icm.ICMConfig(learning_rate=1e-3))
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


def test_discerns_embedding_has_a_finite_gradient_at_the_exactly_zero_latent():
    """A fresh embedding maps z = 0 to e = 0 (zero biases), where ‖e‖ has no gradient: the
    unit-norm embedding is 0 there, and the gradients of the embedding and of the loss with
    zero final latents are finite."""
    config = discern_reward.DiscernConfig(decoys=3)
    state = discern_reward.init_discern(jax.random.PRNGKey(0), LATENT_DIM, config)
    embedding = discern_reward._embedding(config)
    zero = jnp.zeros((2, LATENT_DIM), jnp.float32)
    np.testing.assert_array_equal(embedding.apply(state.params, zero), 0.0)
    grads = jax.grad(lambda p: jnp.sum(embedding.apply(p, zero)))(state.params)
    goals = jax.random.normal(jax.random.PRNGKey(1), (2, LATENT_DIM))
    decoys = jax.random.normal(jax.random.PRNGKey(2), (config.decoys, LATENT_DIM))
    loss_grads = jax.grad(lambda p: discern_reward.discern_loss(config, p, zero, goals, decoys)[0])(state.params)
    for leaf in jax.tree.leaves((grads, loss_grads)):
        assert np.all(np.isfinite(np.asarray(leaf))), leaf


# ----------------------------------------------------------------------------- AutoGoal GAN


@settings(max_examples=50, deadline=None)
@given(attempts=st.lists(st.integers(0, 12), min_size=1, max_size=30), min_attempts=st.integers(1, 4), data=st.data())
def test_gan_labels_are_one_exactly_inside_r_min_r_max_among_goals_with_min_attempts(attempts, min_attempts, data):
    successes = [data.draw(st.integers(0, n)) for n in attempts]
    config = goal_gan.GoalGANConfig()
    labels, labelled = goal_gan.intermediate_difficulty_labels(jnp.asarray(attempts, jnp.float32),
                                                               jnp.asarray(successes, jnp.float32),
                                                               config.r_min, config.r_max, min_attempts)
    for n, k, label, was_labelled in zip(attempts, successes, np.asarray(labels), np.asarray(labelled)):
        assert bool(was_labelled) == (n >= min_attempts)
        assert label == float(n >= min_attempts and config.r_min <= k / n <= config.r_max), (n, k, label)


def test_gan_counts_episodes_by_goal_and_its_discriminator_separates_good_from_bad_goals():
    config = goal_gan.GoalGANConfig(gan_goals=4, replayed_goals=2, gan_steps=300)
    offsets = 0.01 * jnp.arange(6.0)[:, None]  # distinct entries, the good ones 0.04 apart at most
    goals = jnp.concatenate([jnp.full((3, LATENT_DIM), 2.0), jnp.full((3, LATENT_DIM), -2.0)]) + offsets
    state = goal_gan.init_goal_gan(jax.random.PRNGKey(0), config, goals, jnp.zeros((6, 2), jnp.float32))
    # Episodes: goal 0 twice (one success), goal 4 once (a failure); an uncounted one changes nothing.
    ids, success = jnp.asarray([0, 0, 4]), jnp.asarray([1.0, 0.0, 0.0])
    counted = goal_gan.record_episodes(state, ids, success, jnp.asarray(True))
    np.testing.assert_array_equal(counted.attempts, [2, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(counted.successes, [1, 0, 0, 0, 0, 0])
    assert int(counted.drawn) == 3
    skipped = goal_gan.record_episodes(counted, ids, success, jnp.asarray(False))
    assert_trees_equal(skipped, counted)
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


def test_a_goal_tried_fewer_than_min_attempts_times_takes_no_part_in_the_label_round():
    """Goal 0 tried twice, one success (good); goal 1 twice, no success (bad); goal 2 once (not
    labelled): the round's labelled fraction is 2/3, its success rate and good fraction are
    over goals 0 and 1 only, and the trained discriminator does not depend on where goal 2 is
    (1e-6: the zero weight removes it exactly; moving it changes a discriminator that trains
    on it by 1e-3 and more)."""
    config = goal_gan.GoalGANConfig(gan_goals=2, replayed_goals=1, gan_steps=20)
    goals = jnp.stack([jnp.full((LATENT_DIM,), 1.0), jnp.full((LATENT_DIM,), -1.0), jnp.full((LATENT_DIM,), 3.0)])
    ids, success = jnp.asarray([0, 0, 1, 1, 2]), jnp.asarray([1.0, 0.0, 0.0, 0.0, 0.0])

    def counted(goals):
        state = goal_gan.init_goal_gan(jax.random.PRNGKey(0), config, goals, goals)
        return goal_gan.record_episodes(state, ids, success, jnp.asarray(True))

    round_with_goals = jax.jit(lambda goals: goal_gan.label_round(counted(goals), config, lambda z: z,
                                                                  jax.random.PRNGKey(1)))
    np.testing.assert_array_equal(counted(goals).attempts, [2, 2, 1])
    state, metrics = round_with_goals(goals)
    assert float(metrics["gan_labelled_fraction"]) == pytest.approx(2 / 3)
    assert float(metrics["gan_good_fraction"]) == pytest.approx(0.5)
    assert float(metrics["gan_success_rate"]) == pytest.approx(0.25)
    moved, _ = round_with_goals(goals.at[2].set(-3.0))
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7),
                 moved.discriminator, state.discriminator)


def test_an_episode_succeeds_at_any_step_or_at_its_last_step_only():
    """distances [H = 4, E = 4], threshold 1: env 0 below it at the last step only, env 1 at a
    middle step only, env 2 never, env 3 at every step."""
    far, near = 2.0, 0.5
    distances = jnp.asarray([[far, far, far, near],
                             [far, near, far, near],
                             [far, far, far, near],
                             [near, far, far, near]])
    np.testing.assert_array_equal(goal_gan.episode_success(distances, 1.0, "any_step"), [1, 1, 0, 1])
    np.testing.assert_array_equal(goal_gan.episode_success(distances, 1.0, "final_step"), [1, 0, 0, 1])
    assert goal_gan.episode_success(distances, 1.0, "any_step").dtype == jnp.float32
    with pytest.raises(ValueError, match="success_at"):
        goal_gan.episode_success(distances, 1.0, "first_step")


def test_the_rollouts_success_trace_covers_the_frames_after_each_action():
    """The rollout's scan measures the frame each action is taken from (frames 0 … H − 1); the
    GAN's trace is frames 1 … H, the last one measured after the scan: a goal reached only at
    the start frame is not a success, one reached only at the final frame is."""
    from skewfit_jax.learner.iteration import distances_after_actions

    horizon = 5
    step_distances = jnp.broadcast_to(jnp.arange(horizon, dtype=jnp.float32)[:, None], (horizon, 2))  # frame t: t
    trace = distances_after_actions(step_distances, jnp.full((2,), float(horizon)))
    np.testing.assert_array_equal(trace, np.broadcast_to(np.arange(1.0, horizon + 1)[:, None], (horizon, 2)))
    start_only = jnp.asarray([0.0, 9.0, 9.0])[:, None]  # [H = 3, E = 1] frames 0 … 2: reached at frame 0
    final_only = jnp.asarray([0.5])  # frame 3
    reached_at_start = distances_after_actions(start_only, jnp.asarray([9.0]))
    reached_at_end = distances_after_actions(jnp.full((3, 1), 9.0), final_only)
    assert reached_at_start.shape == reached_at_end.shape == (3, 1)
    for success_at in goal_gan.SUCCESS_AT:
        assert float(goal_gan.episode_success(reached_at_start, 1.0, success_at)[0]) == 0.0, success_at
        assert float(goal_gan.episode_success(reached_at_end, 1.0, success_at)[0]) == 1.0, success_at


def _ring_success_rate(goals):
    """The toy's success rate of goals [G, 2]: 1 inside radius 1 (easy), 0.5 for 1 ≤ r < 2
    (intermediate), 0 beyond (hard)."""
    radius = jnp.linalg.norm(goals, axis=-1)
    return jnp.where(radius < 1.0, 1.0, jnp.where(radius < 2.0, 0.5, 0.0))


def _generated_fractions(state, config, n=2000):
    """(easy, intermediate, hard) fractions of n generated goals (the generator, no jitter)."""
    generator, _ = goal_gan._networks(config, 2)
    radius = jnp.linalg.norm(generator.apply(state.generator, jax.random.normal(jax.random.PRNGKey(99),
                                                                                 (n, config.noise_dim))), axis=-1)
    return tuple(float(jnp.mean(inside)) for inside in (radius < 1.0, (radius >= 1.0) & (radius < 2.0), radius >= 2.0))


def test_the_gans_generated_goals_move_to_the_intermediate_difficulty_region_within_a_few_label_rounds():
    """A toy goal space where success depends on the goal's region (`_ring_success_rate`; each
    goal of a set tried twice, an intermediate one succeeding once): from a generator whose
    goals lie mostly in the easy disc, four label rounds (labels, LSGAN training, old goals,
    a new set) put most generated goals in the intermediate ring. Over 8 initialisations and
    XLA's level 0 and default optimisation the fraction after four rounds was 0.53-0.99 (mean
    0.86; 0.83-0.98 for the three used here, mean 0.9), from 0.03-0.39 before. A GAN that
    labels every labelled goal good imitates the goal set instead (0.52-0.61)."""
    config = goal_gan.GoalGANConfig(gan_goals=30, replayed_goals=15, gan_steps=150)
    ids = jnp.arange(config.goal_set_size)

    @jax.jit
    def one_round(state, key):
        rate = _ring_success_rate(state.goals)
        for attempt in range(2):
            success = jnp.where(rate == 0.5, float(attempt == 0), rate)
            state = goal_gan.record_episodes(state, ids, success, jnp.asarray(True))
        return goal_gan.label_round(state, config, lambda z: z, key)[0]

    after = []
    for seed in (0, 1, 2):
        keys = jax.random.split(jax.random.PRNGKey(seed), 6)
        first_set = 1.5 * jax.random.normal(keys[0], (config.goal_set_size, 2))  # the "prior"
        state = goal_gan.init_goal_gan(keys[1], config, first_set, first_set)
        easy, intermediate, _ = _generated_fractions(state, config)
        assert easy > 0.6 and intermediate < 0.3, (seed, easy, intermediate)
        for key in keys[2:]:
            state = one_round(state, key)
        after.append(_generated_fractions(state, config))
        assert after[-1][1] > 0.5, (seed, after[-1])
    assert np.mean([fractions[1] for fractions in after]) > 0.75, after


# ----------------------------------------------------------------------------- in the learner


def _pointmass_trainer(**changes):
    from envs_mjx.pointmass_env import PointMassEnv
    from skewfit_jax import learner, observation_models
    from skewfit_jax import learner_config as lc
    from skewfit_jax.sac import SACConfig

    env = PointMassEnv()
    settings = dict(
        num_envs=2, episode_length=25, episodes_per_iteration=2, iterations_per_evaluation=3, replay_capacity=2600,
        sac_batch_size=64, sac_updates_per_env_step=1, sac_updates_per_block=50, min_env_steps_before_training=200,
        vae_batch_size=64, vae_schedule=lc.VAESchedule(epoch_env_steps=100, mle_epochs=2, mle_batches=20,
                                                       skew_batches=10),
        num_eval_envs=4)
    config = lc.LearnerConfig(**{**settings, **changes})
    return learner.make_train(config, env, observation_models.make_state_observation_model(),
                              SACConfig(policy_hidden_sizes=(32, 32), q_hidden_sizes=(32, 32)),
                              env.eval_goal_set(jax.random.PRNGKey(7), 16), [0.0])


@pytest.mark.parametrize("changes", [
    dict(goal_source="diverse_buffer", relabel_goal_source="exploration", reward="discern",
         exploration_bonus="count", goal_buffer=diverse_goals.GoalBufferConfig(size=64)),
    dict(goal_source="goal_gan", exploration_bonus="icm",
         goal_gan=goal_gan.GoalGANConfig(gan_goals=2, replayed_goals=2, iterations_per_goal_set=2, gan_steps=20)),
], ids=["discern+count", "goal_gan+icm"])
def test_the_methods_state_trains_in_the_learner_and_resumes_bit_for_bit(tmp_path, changes):
    """Three chunks straight against one, a checkpoint and two more: the same carry and rows
    bit for bit; the methods' state moved (the goal buffer filled, the embedding, ICM and the
    GAN trained, label rounds drew new goal sets), and their metrics are in the rows."""
    from tree_compare import assert_trees_equal

    from skewfit_jax import checkpoint

    trainer = _pointmass_trainer(**changes)
    start = trainer.init(jax.random.PRNGKey(0), 1)
    initial = jax.device_get(start.runs.baseline)
    straight, rows = start, []
    for _ in range(3):
        straight, outputs = trainer.run_chunk(straight)
        rows.append(jax.device_get(outputs._replace(seconds=None)))  # wall times differ
    resumed, _ = trainer.run_chunk(trainer.init(jax.random.PRNGKey(0), 1))
    checkpoint.save_checkpoint(tmp_path, 1, resumed, {})
    target = jax.eval_shape(lambda key: trainer.init(key, 1), jax.random.PRNGKey(0))
    restored, _ = checkpoint.restore_checkpoint(tmp_path, 1, target)
    for expected in rows[1:]:
        restored, outputs = trainer.run_chunk(restored)
        assert_trees_equal(jax.device_get(outputs._replace(seconds=None)), expected)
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


# ----------------------------------------------------------------------------- what reaches SAC and the rollout
#
# One run of the point-mass learner (identity encoder: a latent is its 2-D state), a replay
# buffer written by hand so that each frame's first coordinate is its time in the episode
# (a transition into an episode's last frame is recognisable from its next latent), and the
# SAC update replaced by a probe that reports what the SACBatch of each block holds.

HORIZON = 25


@pytest.fixture(scope="module")
def pointmass_run():
    """(a plain point-mass run (the grid's row 0, seed 0) with 2 episodes per env written by
    `_written_buffer`, its clock): what each test below gives its method's state."""
    from skewfit_jax.learner import pipeline

    trainer = _pointmass_trainer(sac_updates_per_block=100)
    run = jax.jit(lambda key: jax.tree.map(lambda leaf: leaf[0, 0], pipeline.init_grid(
        trainer.spec, key, jnp.zeros(1), 1).runs))(jax.random.PRNGKey(0))
    zero = jnp.zeros((), jnp.int32)
    clock = pipeline.Clock(iteration=zero, env_steps=zero, vae_phases=zero)
    return run.replace(replay=_written_buffer(run.replay, 2, jax.random.PRNGKey(1))), clock


def _one_run(base, **changes):
    """(spec, run, clock): the point-mass learner with `changes` (SAC's 100 updates of an
    iteration in one block), base's run with that method's fresh state."""
    from skewfit_jax.learner import pipeline

    trainer = _pointmass_trainer(**{"sac_updates_per_block": 100, **changes})
    run, clock = base
    state = pipeline.init_method_state(trainer.spec, run.model, jax.random.PRNGKey(2))
    return trainer.spec, run.replace(baseline=state), clock


def _written_buffer(buffer, episodes: int, rng):
    """buffer with `episodes` episodes per env of H + 1 frames [t, u] (u uniform in [-1, 1]),
    random actions, and a goal per episode drawn N(0, I)."""
    from skewfit_jax import replay as replay_lib

    envs = buffer.frames.shape[1]
    keys = jax.random.split(rng, 3)
    add_step = jax.jit(replay_lib.add_step)
    noise = jax.random.uniform(keys[0], (episodes, HORIZON + 1, envs), minval=-1.0, maxval=1.0)
    actions = jax.random.uniform(keys[1], (episodes, HORIZON + 1, envs, buffer.actions.shape[-1]), minval=-1.0)
    goals = jax.random.normal(keys[2], (episodes, envs, 2))
    for episode in range(episodes):
        for t in range(HORIZON + 1):
            frames = jnp.stack([jnp.full((envs,), float(t)), noise[episode, t]], axis=-1)
            buffer = add_step(buffer, frames, actions[episode, t], frames, goals[episode], goals[episode],
                              jnp.full((envs,), t == 0))
    return buffer


def _probe_sac_phase(monkeypatch, spec, run, clock, probe):
    """Run `iteration.sac_phase` with the SAC update replaced: probe(block: SACBatch) -> dict of
    [] values, averaged over the blocks as sac_phase averages metrics (names prefixed sac_)."""
    from skewfit_jax.learner import iteration

    monkeypatch.setattr(iteration, "sac_update_block", lambda state, block, key: (state, probe(block)))
    _, metrics = iteration.sac_phase(spec, run, clock, jax.random.PRNGKey(5))
    return {name: float(value) for name, value in metrics.items()}


def _distance(block):
    return jnp.linalg.norm(block.goal - block.next_obs, axis=-1)


@pytest.mark.parametrize("bonus", ["count", "icm"])
def test_the_exploration_bonus_adds_to_the_sac_batchs_reward_exactly_what_the_mechanism_computes(
        monkeypatch, pointmass_run, bonus):
    """SACBatch.reward = −‖g − z′‖ + bonus, the bonus recomputed here from the mechanism's
    definition: β / √n(code(z′)) with n counted in numpy over the written slots, or
    η/2 ‖f(φ(z), a) − φ(z′)‖² with the ICM networks as the block found them."""
    from skewfit_jax import replay as replay_lib

    spec, run, clock = _one_run(pointmass_run, exploration_bonus=bonus,
                                count=count_bonus.CountConfig(bits=4, scale=0.5), icm=icm.ICMConfig(eta=10.0))
    config = spec.config
    if bonus == "count":
        projection = np.asarray(run.baseline["count_projection"])
        written = np.asarray(replay_lib.written_mask(run.replay)).reshape(-1)
        latents = np.asarray(replay_lib.flat_latents(run.replay))[written]
        signs = [tuple(row) for row in (latents @ projection.T > 0)]
        table = {code: signs.count(code) for code in set(signs)}
        codes = list(table)
        code_counts = jnp.asarray([table[c] for c in codes], jnp.float32)  # [K]
        code_signs = jnp.asarray(np.asarray(codes, bool))  # [K, k]

        def expected_bonus(block):
            match = jnp.all((block.next_obs @ jnp.asarray(projection).T > 0)[..., None, :] == code_signs, axis=-1)
            return config.count.scale / jnp.sqrt(jnp.sum(jnp.where(match, code_counts, 0.0), axis=-1))
    else:
        networks, params = icm._networks(config.icm, spec.replay_config.action_dim), run.baseline["icm"].params
        block_updates = config.sac_updates_per_block
        assert block_updates == config.sac_updates_per_iteration  # one block: the networks as initialised

        def expected_bonus(block):
            _, predicted, target = networks.apply(params, block.obs, block.action, block.next_obs)
            return 0.5 * config.icm.eta * jnp.sum(jnp.square(predicted - target), axis=-1)

    def probe(block):
        bonus_here = block.reward + config.reward_scale * _distance(block)
        expected = expected_bonus(block)
        return {"error": jnp.max(jnp.abs(bonus_here - expected)), "bonus": jnp.mean(expected)}

    metrics = _probe_sac_phase(monkeypatch, spec, run, clock, probe)
    assert metrics["sac_bonus"] > 1e-3, metrics  # a bonus that matters at this scale
    assert metrics["sac_error"] < 1e-4 * max(1.0, metrics["sac_bonus"]), metrics
    np.testing.assert_allclose(metrics["sac_exploration_bonus"], metrics["sac_bonus"], rtol=1e-4)


@pytest.mark.parametrize("reward_steps", ["final", "every"])
def test_discerns_reward_replaces_the_distance_on_the_transitions_into_an_episodes_last_frame_only(
        monkeypatch, pointmass_run, reward_steps):
    """reward_steps="final": SACBatch.reward is max(0, ξ(z′)·ξ(g)) where z′ is an episode's
    last frame (first coordinate H) and 0 elsewhere; "every": the learned reward everywhere.
    (Without reward="discern" the base reward is −‖g − z′‖ everywhere: the bonus test above.)"""
    changes = dict(goal_source="diverse_buffer", relabel_goal_source="exploration",
                   goal_buffer=diverse_goals.GoalBufferConfig(size=16))
    spec, run, clock = _one_run(pointmass_run, reward="discern",
                                discern=discern_reward.DiscernConfig(reward_steps=reward_steps), **changes)
    entries = jax.random.normal(jax.random.PRNGKey(3), (16, 2))  # the decoys of the embedding's steps
    run = run.replace(baseline={**run.baseline, "goal_buffer": diverse_goals.consider_all(
        run.baseline["goal_buffer"], entries, entries, jax.random.PRNGKey(4), spec.config.goal_buffer)})
    state = run.baseline["discern"]
    assert spec.config.sac_updates_per_block == spec.config.sac_updates_per_iteration  # one block, ξ as initialised

    def probe(block):
        final = block.next_obs[..., 0] == float(HORIZON)
        learned = discern_reward.discern_reward(state, block.next_obs, block.goal)
        expected = jnp.where(final, learned, 0.0) if reward_steps == "final" else learned
        return {"error": jnp.max(jnp.abs(block.reward - expected)), "final": jnp.mean(final.astype(jnp.float32)),
                "learned_at_final": jnp.sum(jnp.where(final, learned, 0.0)) / jnp.maximum(jnp.sum(final), 1),
                "learned_elsewhere": jnp.sum(jnp.where(final, 0.0, learned)) / jnp.maximum(jnp.sum(~final), 1)}

    metrics = _probe_sac_phase(monkeypatch, spec, run, clock, probe)
    assert np.isfinite(metrics["sac_discern_loss"]), metrics
    assert metrics["sac_error"] < 1e-6, metrics
    assert 0.0 < metrics["sac_final"] < 0.2, metrics  # 1 in 25 transitions of an episode, plus future goals' rows
    assert metrics["sac_learned_at_final"] > 0.05 and metrics["sac_learned_elsewhere"] > 0.05, metrics  # nonzero ξ·ξ



def _goal_rows(goals, candidates):
    """[n] bool: each of goals [n, Z] equals one of candidates [m, Z]."""
    return np.any(np.all(np.asarray(goals)[:, None] == np.asarray(candidates)[None], axis=-1), axis=-1)


@pytest.mark.parametrize("method", ["goal_gan", "diverse_buffer"])
def test_a_methods_goals_are_the_rollouts_goals_and_the_relabelled_batch_rows_goals(pointmass_run, method):
    """The episodes of an iteration pursue the method's goals (the goal GAN's set in its order,
    each goal once before any twice; DISCERN's buffer entries) and store them as the rollout
    goal; a SAC batch's "sampled" rows take goals from the same source; the goal GAN counts the
    episodes against the goals they pursued, and none of the pre-collection's."""
    from skewfit_jax import replay as replay_lib
    from skewfit_jax.goal_distribution import relabel_goal_sampler
    from skewfit_jax.learner import iteration

    changes = dict(goal_source=method, relabel_goal_source="exploration",
                   goal_gan=goal_gan.GoalGANConfig(gan_goals=2, replayed_goals=1, iterations_per_goal_set=2,
                                                   gan_steps=5),
                   goal_buffer=diverse_goals.GoalBufferConfig(size=8))
    # A pre-collection of one iteration (200 env steps): the clock at 200 explores with the
    # method's goals, the same program at 0 with prior goals (the clock is an argument).
    spec, run, _ = _one_run(pointmass_run, pre_collection_env_steps=200, **changes)
    run = run.replace(replay=replay_lib.init_replay_buffer(spec.replay_config))  # the rollout writes from row 0
    clock = pointmass_run[1].replace(env_steps=jnp.asarray(200, jnp.int32))
    if method == "diverse_buffer":  # a buffer of 8 distinct entries
        entries = jax.random.normal(jax.random.PRNGKey(3), (8, 2))
        run = run.replace(baseline={**run.baseline, "goal_buffer": diverse_goals.consider_all(
            run.baseline["goal_buffer"], entries, entries, jax.random.PRNGKey(4), spec.config.goal_buffer)})
        source = entries
    else:
        source = run.baseline["goal_gan"].goals
        order = np.asarray(run.baseline["goal_gan"].order)
    rollout = jax.jit(lambda r, c, key: iteration.rollout(spec, r, c, key))
    rolled, _ = rollout(run, clock, jax.random.PRNGKey(6))
    buffer = rolled.replay
    stored = np.asarray(buffer.goal_latents[:2]).reshape(-1, 2)  # episodes 0, 1 of the 2 envs
    assert _goal_rows(stored, source).all()
    if method == "goal_gan":  # episode k of env e took order[(2k + e) % 3]: 4 episodes, each goal once first
        np.testing.assert_array_equal(stored, np.asarray(source)[order[np.arange(4) % 3]])
        expected_attempts = np.zeros(3)
        np.add.at(expected_attempts, order[np.arange(4) % 3], 1.0)
        np.testing.assert_array_equal(rolled.baseline["goal_gan"].attempts, expected_attempts)
        assert int(rolled.baseline["goal_gan"].drawn) == 4
    batch = replay_lib.sample_rl_batch(buffer, jax.random.PRNGKey(7), 64, relabel_goal_sampler(spec, rolled, clock),
                                       spec.config.relabel_fractions)
    n_rollout, n_sampled, _ = replay_lib.relabel_counts(64, spec.config.relabel_fractions)
    assert _goal_rows(batch.z_goal[:n_rollout], stored).all()
    assert _goal_rows(batch.z_goal[n_rollout:n_rollout + n_sampled], source).all()
    assert len(np.unique(np.asarray(batch.z_goal[n_rollout:n_rollout + n_sampled]), axis=0)) > 1

    if method == "goal_gan":  # the same iteration inside the pre-collection: prior goals, nothing counted
        rolled, _ = rollout(run, pointmass_run[1], jax.random.PRNGKey(6))
        assert not _goal_rows(np.asarray(rolled.replay.goal_latents[:2]).reshape(-1, 2), source).any()
        uncounted = rolled.baseline["goal_gan"]
        assert float(jnp.sum(uncounted.attempts)) == 0.0 and int(uncounted.drawn) == 0
