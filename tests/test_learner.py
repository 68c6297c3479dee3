"""The fused Skew-Fit learner (the skewfit_jax/learner package) end to end on CPU-sized settings.

One small point-mass configuration (2 envs × 2 episodes × 25 steps per iteration, SAC
32-32, batch 64) is compiled once per module and shared: alpha = 0 sampling is exactly
uniform, the step runs under jit(vmap) over 2 alphas × 2 seeds with the documented shapes
and schedule, checkpoint resume is bit-identical, and a short run learns (final distance
well below the untrained policy's). An image smoke test runs the conv-VAE path on a tiny
Visual Pusher.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tree_compare import assert_trees_close, assert_trees_equal

from envs_mjx.pointmass_env import PointMassEnv
from skewfit_jax import checkpoint, learner, observation_models, replay, skew
from skewfit_jax import learner_config as lc
from skewfit_jax.goal_distribution import goal_sampling_cdf
from skewfit_jax.learner import evaluation
from skewfit_jax.learner.schedule import traced_once
from skewfit_jax.sac import SACConfig

ALPHAS = [-1.0, 0.0]
NUM_SEEDS = 2
ITERATIONS_PER_CHUNK = 5
STEPS_PER_ITERATION = 100  # 2 envs × 2 episodes × 25 steps


def pointmass_config(**changes) -> lc.LearnerConfig:
    settings = dict(
        num_envs=2, episode_length=25, episodes_per_iteration=2, iterations_per_evaluation=ITERATIONS_PER_CHUNK,
        replay_capacity=2600, sac_batch_size=64, sac_updates_per_env_step=1, sac_updates_per_block=50,
        min_env_steps_before_training=200, goal_source="skewed_buffer", vae_batch_size=64,
        vae_schedule=lc.VAESchedule(epoch_env_steps=100, mle_epochs=2, mle_batches=20, skew_batches=10),
        num_eval_envs=16)
    settings.update(changes)
    return lc.LearnerConfig(**settings)


@pytest.fixture(scope="module")
def trainer():
    env = PointMassEnv()
    return learner.make_train(pointmass_config(), env, observation_models.make_state_observation_model(),
                              SACConfig(policy_hidden_sizes=(32, 32), q_hidden_sizes=(32, 32)),
                              env.eval_goal_set(jax.random.PRNGKey(7), 64), ALPHAS)


def fresh_carry(trainer):
    return trainer.init(jax.random.PRNGKey(0), NUM_SEEDS)


@pytest.fixture(scope="module")
def one_chunk(trainer):
    carry, outputs = trainer.run_chunk(fresh_carry(trainer))
    return carry, jax.device_get(outputs)


def run_of(carry, a: int, s: int):
    return jax.tree.map(lambda leaf: leaf[a, s], carry.runs)


# ----------------------------------------------------------------------------- schedule


@pytest.mark.parametrize("schedule", [lc.paper_schedule(1), lc.paper_schedule(2), lc.release_schedule("door")])
@pytest.mark.parametrize("steps_per_iteration", [100, 500, 1500])
def test_vae_batches_due_matches_the_paper_schedule(schedule, steps_per_iteration):
    max_epoch_ends = max(1, steps_per_iteration // schedule.epoch_env_steps)
    for start in range(0, 160_000, steps_per_iteration * 37):
        got = int(learner.vae_batches_due(schedule, max_epoch_ends, start, start + steps_per_iteration))
        epochs = range(start // schedule.epoch_env_steps + 1, (start + steps_per_iteration) // schedule.epoch_env_steps + 1)
        assert got == sum(schedule.batches_at_epoch_end(n) for n in epochs), (start, steps_per_iteration)
    # Paper E.7: 1000 MLE batches in each of the first 10 epochs, then 200.
    assert [schedule.batches_at_epoch_end(n) for n in (1, 10, 11)] == [1000, 1000, 200]
    if schedule.slow_after_epoch == 100:  # schedule 2: every 1,000 steps after 50K
        assert [schedule.batches_at_epoch_end(n) for n in (100, 101, 102, 103)] == [200, 0, 200, 0]


def test_config_rejects_iterations_that_straddle_epochs():
    with pytest.raises(ValueError, match=r"env_steps_per_iteration=150 .* vae_schedule.epoch_env_steps=100"):
        pointmass_config(episodes_per_iteration=3, num_envs=2, episode_length=25)
    with pytest.raises(ValueError, match=r"goal_source='buffer'"):
        pointmass_config(goal_source="buffer")
    with pytest.raises(ValueError, match=r"sac_updates_per_block=30 must divide the 100 updates"):
        pointmass_config(sac_updates_per_block=30)


# ----------------------------------------------------------------------------- the fused step


def test_fused_step_runs_under_jit_vmap_over_alphas_and_seeds(trainer, one_chunk):
    carry, outputs = one_chunk
    grid = (len(ALPHAS), NUM_SEEDS)
    for leaf in jax.tree.leaves(carry.runs):
        assert leaf.shape[:2] == grid
    capacity_per_env = 2600 // 2
    assert carry.runs.replay.frames.shape == grid + (capacity_per_env, 2, 2)
    assert carry.runs.replay.frames.dtype == jnp.float32
    # One goal per episode: G = 1300 rows // 26 frames per episode + 2 slots per env.
    assert carry.runs.replay.goal_latents.shape == grid + (52, 2, 2)
    assert carry.runs.replay.goal_observations.shape == grid + (52, 2, 2)
    assert carry.runs.skew.cdf.shape == grid + (2600,)
    np.testing.assert_array_equal(np.asarray(carry.runs.alpha), np.array([[-1.0, -1.0], [0.0, 0.0]], np.float32))
    for name, values in outputs.iteration_metrics.items():
        assert values.shape == (ITERATIONS_PER_CHUNK,) + grid, name
        if name.startswith("skew_"):  # no density pass for alpha = 0: NaN there
            assert np.all(np.isfinite(values[:, 0])) and np.all(np.isnan(values[outputs.phase_flags["skew"], 1])), name
        else:
            assert np.all(np.isfinite(values)), name
    for name, values in outputs.evaluation.items():
        assert values.shape == grid and np.all(np.isfinite(values)), name
    assert {"final_distance", "final_success", "final_latent_distance"} <= set(outputs.evaluation)
    # 500 env steps per run: written frames = 500 · 26 / 25 = 520 = 260 rows per env.
    np.testing.assert_array_equal(np.asarray(carry.runs.replay.steps_written), np.full(grid, 260))
    clock = jax.device_get(carry.clock)
    assert (int(clock.iteration), int(clock.env_steps), int(clock.vae_phases)) == (5, 500, 5)
    assert outputs.evaluation_index == 1 and outputs.episodes.frames.shape == grid + (16, 26, 2)
    assert bool(np.all(np.asarray(carry.runs.skew.ready)))
    # First SAC update at >= 200 env steps (end of iteration 1); skewing from 200 steps on.
    np.testing.assert_array_equal(outputs.phase_flags["sac"], [False, True, True, True, True])
    np.testing.assert_array_equal(outputs.phase_flags["vae"], [True] * 5)
    np.testing.assert_array_equal(outputs.phase_flags["skew"], [False, True, True, True, True])
    metrics = outputs.iteration_metrics
    np.testing.assert_array_equal(metrics["vae_batches"][:, 0, 0], [20, 20, 10, 10, 10])
    np.testing.assert_array_equal(metrics["sac_q_loss"][0], np.zeros(grid))  # no update in iteration 0
    assert np.all(metrics["sac_q_loss"][1:] > 0)
    # 2 SAC updates ... 1 per env step from iteration 1 on: 4 iterations × 100 updates.
    np.testing.assert_array_equal(np.asarray(carry.runs.sac.num_updates), np.full(grid, 400))


def test_the_chunk_traces_each_phase_and_the_env_step_once(monkeypatch):
    """Skipped phases take their zero metrics from the phase's own trace, and exploration
    and evaluation share one trace of the env's step: tracing is most of a warm start."""
    from skewfit_jax import sac

    counts = {"step": 0, "begin_episode": 0, "sac_update": 0}
    env = PointMassEnv()

    def counting(name, function):
        def wrapper(*args, **kwargs):
            counts[name] += 1
            return function(*args, **kwargs)
        return wrapper

    env.step, env.begin_episode = counting("step", env.step), counting("begin_episode", env.begin_episode)
    monkeypatch.setattr(sac, "sac_update_from_noise", counting("sac_update", sac.sac_update_from_noise))
    trainer = learner.make_train(pointmass_config(), env, observation_models.make_state_observation_model(),
                                 SACConfig(policy_hidden_sizes=(8,), q_hidden_sizes=(8,)),
                                 env.eval_goal_set(jax.random.PRNGKey(7), 64), ALPHAS)
    carry = trainer.init(jax.random.PRNGKey(0), 1)
    counts.update(step=0, begin_episode=0, sac_update=0)  # init traces reset, not step
    jax.make_jaxpr(lambda c: trainer.evaluate(trainer.train_chunk(c)[1].snapshot,  # a chunk and its evaluation
                                              learner.own_evaluation(trainer.spec, 1)))(carry)
    assert counts == {"step": 1, "begin_episode": 1, "sac_update": 1}, counts


def test_traced_once_shares_one_jit_per_method_and_accepts_unhashable_owners():
    class Hashable:
        def double(self, x):
            return 2 * x

    class Unhashable(Hashable):
        __hash__ = None

        def __eq__(self, other):
            return isinstance(other, Unhashable)

    owner = Hashable()
    assert traced_once(owner.double) is traced_once(owner.double)
    assert traced_once(owner.double) is not traced_once(Hashable().double)
    np.testing.assert_array_equal(traced_once(Unhashable().double)(jnp.arange(3)), [0, 2, 4])


def test_alpha_is_the_only_difference_until_skewing_starts(one_chunk):
    _, outputs = one_chunk
    metrics = outputs.iteration_metrics
    # Iterations 0 and 1 train the VAE on uniform batches for both alphas (same seeds, same keys).
    # The two alphas are rows of one vmapped program: the same arithmetic, though XLA may
    # vectorise one row and finish another in a remainder loop, hence float32 rounding.
    for t in (0, 1):
        np.testing.assert_allclose(metrics["vae_loss"][t, 0], metrics["vae_loss"][t, 1], rtol=1e-6)
        np.testing.assert_allclose(metrics["exploration_final_latent_distance"][t, 0],
                                   metrics["exploration_final_latent_distance"][t, 1], rtol=1e-6)
    # The refresh at the end of iteration 1 is the first skewed one: alpha = -1 departs from uniform;
    # alpha = 0 has no density pass at all.
    assert np.all(metrics["skew_effective_sample_fraction"][1, 0] < 0.9)
    assert np.all(np.isnan(metrics["skew_effective_sample_fraction"][1:, 1]))
    assert not np.allclose(metrics["vae_loss"][2, 0], metrics["vae_loss"][2, 1], rtol=1e-5)


def test_alpha_zero_samples_uniformly_over_written_slots(trainer, one_chunk):
    carry, _ = one_chunk
    clock = carry.clock
    for s in range(NUM_SEEDS):
        rig, skewfit = run_of(carry, 1, s), run_of(carry, 0, s)
        written = np.asarray(replay.written_mask(rig.replay)).reshape(-1)
        cdf = np.asarray(goal_sampling_cdf(rig, clock))
        # Exactly RIG: the CDF is the running count of written slots, whatever the density.
        np.testing.assert_array_equal(cdf, np.cumsum(written.astype(np.float32)))
        # alpha = 0 never computes skew weights (no density pass): its cached CDF stays empty.
        scored = np.asarray(replay.skew_valid_mask(rig.replay))
        np.testing.assert_array_equal(np.asarray(rig.skew.cdf), 0.0)
        draws = np.asarray(skew.sample_indices(jax.random.PRNGKey(s), jnp.asarray(cdf), 20_000))
        assert written[draws].all()
        counts = np.bincount(draws, minlength=written.size)[written]
        assert counts.mean() == pytest.approx(20_000 / written.sum())
        assert counts.std() < 3 * math.sqrt(counts.mean())  # Poisson-like spread: no slot favoured
        # alpha = -1 samples from its cached p_skewed, which is far from uniform.
        skew_cdf = np.asarray(goal_sampling_cdf(skewfit, clock))
        np.testing.assert_array_equal(skew_cdf, np.asarray(skewfit.skew.cdf))
        skew_probabilities = np.diff(skew_cdf, prepend=0.0)[scored]
        assert skew_probabilities.max() > 10.0 / scored.sum()


def _changed(before, after) -> bool:
    return any(not np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(after)))


@pytest.mark.slow
def test_each_phase_alone_does_its_own_work_and_nothing_else(trainer, one_chunk):
    """`trainer.phases` (for profiling): rollout writes the buffer, sac moves only SAC,
    vae moves only the model and the scores, refresh and density move the weights and not
    the model, evaluate reports the metrics."""
    carry = one_chunk[0]
    copy = lambda: jax.tree.map(jnp.copy, carry)  # the phases donate their input
    runs = carry.runs

    after, metrics = trainer.phases["rollout"](copy())
    assert np.all(np.asarray(after.runs.replay.steps_written - runs.replay.steps_written)
                  == 2 * 26)  # 2 episodes × (25 steps + the final frame)
    assert not _changed(runs.sac, after.runs.sac) and not _changed(runs.model, after.runs.model)

    after, metrics = trainer.phases["sac"](copy())
    assert _changed(runs.sac.policy_params, after.runs.sac.policy_params)
    assert not _changed(runs.replay, after.runs.replay) and not _changed(runs.model, after.runs.model)
    assert np.all(np.isfinite(np.asarray(metrics["sac_q_loss"])))

    after, metrics = trainer.phases["vae"](copy())
    assert _changed(runs.model, after.runs.model) and not _changed(runs.sac, after.runs.sac)
    np.testing.assert_array_equal(np.asarray(after.runs.replay.scored),
                                  np.asarray(jax.vmap(jax.vmap(replay.written_mask))(after.runs.replay)))
    assert np.all(np.asarray(metrics["vae_batches"]) == trainer.config.vae_schedule.skew_batches)

    assert _changed(runs.skew.cdf[0], after.runs.skew.cdf[0])  # a new model: new weights (alpha = -1)
    np.testing.assert_array_equal(np.asarray(after.runs.skew.cdf[1]), np.asarray(runs.skew.cdf[1]))  # alpha = 0: none

    after, metrics = trainer.phases["refresh"](copy())
    assert not _changed(runs.model, after.runs.model) and not _changed(runs.sac, after.runs.sac)
    # The chunk ended with a refresh of this model with the same keys: the same weights again
    # (computed by another program than the chunk's: to float32 rounding).
    np.testing.assert_allclose(np.asarray(after.runs.skew.cdf), np.asarray(runs.skew.cdf), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(after.runs.replay.scored),
                                  np.asarray(jax.vmap(jax.vmap(replay.written_mask))(after.runs.replay)))

    after, metrics = trainer.phases["density"](copy())
    assert not _changed(runs.replay, after.runs.replay) and not _changed(runs.model, after.runs.model)
    np.testing.assert_allclose(np.asarray(after.runs.skew.cdf), np.asarray(runs.skew.cdf), rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(metrics["skew_mean_log_density"][0])))
    assert np.all(np.isnan(np.asarray(metrics["skew_mean_log_density"][1])))  # alpha = 0: not computed

    after, metrics = trainer.phases["evaluate"](copy())
    assert metrics["final_distance"].shape == (len(ALPHAS), NUM_SEEDS)
    assert set(trainer.phases) == set(learner.PHASES)


def test_checkpoint_resume_reproduces_the_uninterrupted_run(trainer, tmp_path):
    uninterrupted = fresh_carry(trainer)
    uninterrupted_outputs = []
    for _ in range(3):
        uninterrupted, outputs = trainer.run_chunk(uninterrupted)
        uninterrupted_outputs.append(jax.device_get(outputs._replace(seconds=None)))  # wall times differ

    resumed = fresh_carry(trainer)
    resumed, _ = trainer.run_chunk(resumed)
    checkpoint.save_checkpoint(tmp_path, 1, resumed, {"completed_chunks": 1})
    del resumed
    target = jax.eval_shape(lambda key: trainer.init(key, NUM_SEEDS), jax.random.PRNGKey(0))
    restored, metadata = checkpoint.restore_checkpoint(tmp_path, checkpoint.latest_step(tmp_path), target)
    assert metadata == {"completed_chunks": 1}
    resumed_outputs = []
    for _ in range(2):
        restored, outputs = trainer.run_chunk(restored)
        resumed_outputs.append(jax.device_get(outputs._replace(seconds=None)))

    # The same compiled chunk runs on both sides: bit for bit.
    assert_trees_equal(restored, uninterrupted)
    for expected, got in zip(uninterrupted_outputs[1:], resumed_outputs):
        assert_trees_equal(got, expected)


def _reference_episodes(spec, snapshot, goals, start_env_state):
    """One run's episodes as the per-episode function plays them, outside the `evaluate`
    program: (final env states, per-episode metrics, frames)."""
    return jax.jit(lambda snap, g, start: evaluation.evaluation_episode(spec, snap.model, snap.policy_params, start,
                                                                        g))(snapshot, goals, start_env_state)


def test_one_evaluate_program_plays_the_runs_own_evaluations_and_fresh_episodes(trainer, one_chunk):
    """The `evaluate` program against the per-episode function run on its own for one run:
    the run's evaluation number k (its start envs, `evaluation_goals`) and fresh episodes
    (envs reset from fold_in(key, episode), given goals); the same final states, metrics and
    frames to relative 1e-5 (two programs, fused differently), the evaluation's means the
    episodes' means, and the carry continues from the envs its evaluation ended in."""
    spec = trainer.spec
    carry, outputs = one_chunk
    snapshot = jax.tree.map(lambda leaf: leaf[0, 1], outputs.snapshot)  # alpha -1, seed 1
    own = jax.device_get(trainer.evaluate(outputs.snapshot, learner.own_evaluation(spec, 3)))
    goals = learner.evaluation_goals(spec, snapshot.rng, 3)
    final, metrics, frames = _reference_episodes(spec, snapshot, goals, snapshot.start_env_state)
    why = "the evaluate program and the per-episode function are two programs"
    pick = lambda tree: jax.tree.map(lambda leaf: leaf[0, 1], tree)  # noqa: E731
    assert_trees_close((pick(own.final_env_state), pick(own.metrics), pick(own.frames)), (final, metrics, frames),
                       rtol=1e-5, atol=1e-6, why=why)
    np.testing.assert_array_equal(pick(own.goal_observations), goals.image)
    for name, values in own.metrics.items():
        np.testing.assert_allclose(own.means[name], np.mean(values, axis=-1), rtol=1e-6, atol=1e-7)
    other = trainer.evaluate(outputs.snapshot, learner.own_evaluation(spec, 4))
    assert not np.allclose(other.goal_observations, own.goal_observations)  # the index picks the goals

    key = np.array([0, 11], np.uint32)
    fresh_goals = jax.tree.map(lambda leaf: leaf[20:36], spec.eval_goals)
    fresh = jax.device_get(trainer.evaluate(outputs.snapshot, learner.fresh_episodes(spec, key, 5, fresh_goals)))
    starts = jax.vmap(spec.env.reset)(jax.vmap(lambda i: jax.random.fold_in(key, i))(5 + jnp.arange(16)))
    final, metrics, frames = _reference_episodes(spec, snapshot, fresh_goals, starts)
    assert_trees_close((pick(fresh.final_env_state), pick(fresh.metrics), pick(fresh.frames)),
                       (final, metrics, frames), rtol=1e-5, atol=1e-6, why=why)

    moved = learner.pipeline.keep_evaluated_envs(spec, carry, own.final_env_state)
    assert not np.allclose(own.final_env_state.obs, carry.runs.eval_env_state.obs)  # the episodes moved the envs
    assert_trees_equal(moved.runs.eval_env_state, own.final_env_state)
    assert_trees_equal(moved.runs.env_state, carry.runs.env_state)


def test_fresh_episodes_of_any_count_are_calls_of_the_one_program(trainer, one_chunk):
    """20 goals in calls of 16 (the last padded): every episode as the one-call result of
    its own batch; the goals in order."""
    spec = trainer.spec
    _, outputs = one_chunk
    goals = jax.tree.map(lambda leaf: leaf[:20], spec.eval_goals)
    key = np.array([0, 3], np.uint32)
    played = learner.play_fresh_episodes(trainer, outputs.snapshot, goals, key)
    assert played["final_distance"].shape == (2, NUM_SEEDS, 20)
    np.testing.assert_array_equal(played["goal_observations"][0, 0], goals.image)
    first = jax.device_get(trainer.evaluate(outputs.snapshot, learner.fresh_episodes(
        spec, key, 0, jax.tree.map(lambda leaf: leaf[:16], goals))))
    np.testing.assert_array_equal(played["final_distance"][..., :16], first.metrics["final_distance"])
    np.testing.assert_array_equal(played["frames"][:, :, :16], first.frames)


def test_the_evaluation_number_counts_evaluated_chunks_from_the_pre_collection():
    config = pointmass_config()  # 500 env steps a chunk
    assert [learner.evaluation_index(config, steps) for steps in (0, 500, 1000)] == [0, 1, 2]
    collecting = pointmass_config(pre_collection_env_steps=1000)
    assert [learner.evaluation_index(collecting, steps) for steps in (1000, 1500, 2000)] == [0, 1, 2]
    assert not learner.evaluation_due(collecting, 500) and learner.evaluation_due(collecting, 1000)


@pytest.mark.slow
def test_pointmass_run_learns_to_reach_goals(trainer):
    carry, snapshot, buffer_metrics = trainer.start(jax.random.PRNGKey(0), NUM_SEEDS)
    carry, _, untrained = learner.evaluate_carry(trainer, carry, snapshot, buffer_metrics, 0)
    untrained_distance = float(np.mean(untrained["final_distance"]))
    assert untrained_distance > 1.0  # the untrained policy barely moves from the start corner
    for _ in range(6):  # 3,000 env steps per run
        carry, outputs = trainer.run_chunk(carry)
    final_distance = np.asarray(outputs.evaluation["final_distance"])
    assert final_distance.mean() < 0.4 * untrained_distance, final_distance
    assert np.all(final_distance < 0.7 * untrained_distance), final_distance


# ----------------------------------------------------------------------------- images


@pytest.mark.slow
def test_image_pusher_smoke(tmp_path):
    """A few iterations of the conv-VAE path on a tiny Visual Pusher (3-step episodes), and a
    checkpoint round trip of its carry (mjx.Data holds zero-size arrays)."""
    pusher = pytest.importorskip("envs_mjx.pusher")
    from skewfit_jax import vae_conv
    from skewfit_jax.eval_goals import make_eval_goal_set

    env = pusher.PusherEnv(pusher.PusherConfig(episode_length=3))
    config = lc.LearnerConfig(
        num_envs=2, episode_length=3, episodes_per_iteration=1, iterations_per_evaluation=2, replay_capacity=32,
        sac_batch_size=8, sac_updates_per_env_step=2, sac_updates_per_block=6, min_env_steps_before_training=6,
        goal_source="skewed_buffer", vae_batch_size=4,
        vae_schedule=lc.VAESchedule(epoch_env_steps=6, mle_epochs=1, mle_batches=2, skew_batches=1),
        num_eval_envs=2, full_buffer_chunk_size=16)
    model = observation_models.make_conv_observation_model(vae_conv.ConvVAEConfig(latent_dim=4), num_latent_samples=2,
                                                           density_chunk_size=16)
    trainer = learner.make_train(config, env, model, SACConfig(policy_hidden_sizes=(16,), q_hidden_sizes=(16,)),
                                 make_eval_goal_set(env, jax.random.PRNGKey(3), 4), [-1.0, 0.0])
    carry = trainer.init(jax.random.PRNGKey(0), 1)
    carry, outputs = trainer.run_chunk(carry)
    outputs = jax.device_get(outputs)
    assert carry.runs.replay.frames.dtype == jnp.uint8
    assert carry.runs.replay.frames.shape == (2, 1, 16, 2, 48, 48, 3)
    assert int(carry.runs.replay.frames[0, 0, :8].max()) > 0  # rendered frames were stored
    np.testing.assert_array_equal(outputs.phase_flags["skew"], [True, True])
    for name, values in {**outputs.iteration_metrics, **outputs.evaluation}.items():
        assert np.all(np.isfinite(values[..., 0, :] if name.startswith("skew_") else values)), name
    assert {"final_puck_distance", "final_hand_distance", "final_success"} <= set(outputs.evaluation)
    assert {"exploration_final_puck_distance", "exploration_final_hand_distance",
            "exploration_episodes"} <= set(outputs.iteration_metrics)
    # Right after a refresh (every iteration here ends with one) every stored goal latent is
    # the current encoder's mean of that goal's image, and so is every frame's latent.
    for a in range(2):
        run = jax.tree.map(lambda leaf, a=a: leaf[a, 0], carry.runs)
        goal_images = run.replay.goal_observations.reshape((-1, 48, 48, 3))
        np.testing.assert_allclose(np.asarray(model.encode(run.model, goal_images)),
                                   np.asarray(run.replay.goal_latents).reshape(goal_images.shape[0], -1),
                                   rtol=1e-5, atol=1e-5)
        written = np.asarray(replay.written_mask(run.replay)).reshape(-1)
        frames = replay.flat_frames(run.replay)[np.flatnonzero(written)]
        np.testing.assert_allclose(np.asarray(model.encode(run.model, frames)),
                                   np.asarray(replay.flat_latents(run.replay))[written], rtol=1e-5, atol=1e-5)
        assert int(np.abs(np.asarray(goal_images)).max()) > 0  # goals' images were stored
    samples = trainer.sample_goal_observations(carry, jax.random.PRNGKey(1), 3)
    assert samples.shape == (2, 1, 3, 48, 48, 3) and samples.dtype == jnp.uint8
    assert any(leaf.size == 0 for leaf in jax.tree.leaves(carry))
    checkpoint.save_checkpoint(tmp_path, 1, carry, {})
    target = jax.eval_shape(lambda key: trainer.init(key, 1), jax.random.PRNGKey(0))
    restored, _ = checkpoint.restore_checkpoint(tmp_path, 1, target)
    for a, b in zip(jax.tree.leaves(carry), jax.tree.leaves(restored)):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
